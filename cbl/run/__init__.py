"""A run's processes: the launcher (`cbl train`: the learner in a child process and N
supervised actors beside it, or `--local` in one process), the learner's keeper (restarts
from the checkpoint), where a live run listens (endpoint.py) and what it reports (status.py)."""
