# The two entry points (README): `make demo` and `make test`. Both set everything up first.
VENV    := .venv
PY      := $(VENV)/bin/python
CBL     := $(VENV)/bin/cbl
STAMP   := $(VENV)/.cbl-installed
TASKS   := CBL-DrawerPull-v0 CBL-CubePushSimple-v0 CBL-CubePushDifficult-v0 CBL-CubePushShelf-v0
OUT     ?= out
DEMOS   ?= demos
NUM     ?= 30
TRAIN_SECONDS ?= 240

.PHONY: setup demo test test-fast test-experiments test-chaos test-robot test-long bench roadmaps clean

setup: $(STAMP)

$(STAMP): pyproject.toml deploy/setup.sh deploy/setup-vulkan.sh
	bash deploy/setup.sh
	touch $(STAMP)

# Render each task, record NUM demonstrations of it and replay one into a GIF; then train
# SAC-GMM-HAP on the difficult push with the distributed system for TRAIN_SECONDS and
# print its evaluation (20 ICs) beside the GMM's on the same ICs.
demo: setup
	@mkdir -p $(OUT)
	@for t in $(TASKS); do \
	  $(CBL) render --task $$t --seed 0 --out $(OUT)/$$t.png || exit 1; \
	  $(CBL) demos --task $$t --num $(NUM) --seed 0 --out $(DEMOS)/$$t || exit 1; \
	  $(CBL) replay --traj $(DEMOS)/$$t --episode 0 --out $(OUT)/$$t.gif || exit 1; \
	done
	$(CBL) train --task CBL-CubePushDifficult-v0 --method sac-gmm-hap --budget-seconds $(TRAIN_SECONDS) \
	  --run-dir $(OUT)/train-difficult-sac-gmm-hap
	$(CBL) eval --task CBL-CubePushDifficult-v0 --method gmm --episodes 20 --seed 0
	@echo "pictures in $(OUT)/, demonstrations in $(DEMOS)/, training run in $(OUT)/train-difficult-sac-gmm-hap/"

# Everything but the paper's experiments, the chaos cases, the long robot cases and the
# other whole runs of several processes (the `long` marker): under 6 minutes on 2 cores.
test: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m "not experiment and not chaos and not robot and not long" --durations=20

# `cbl experiment table1 --quick` and the exploration sweep at tiny budgets (about 4
# minutes): every method through the distributed system; CI runs them after make test.
test-experiments: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m experiment

# The fault-injection cases at their quick setting (a few minutes); `cbl chaos` runs them at
# full length. CI runs them after the experiments.
test-chaos: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m chaos

# The robot path through the genuine ur-rtde client against `cbl ursim` at length: pauses,
# stops, the watchdog, SIGKILL and SIGTERM of the bridge, frozen output (a few minutes).
test-robot: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m robot

# test-experiments, test-chaos and test-robot: what CI runs after make test. First, alone,
# the cases whose timing is what they check: the robot path against `cbl ursim` and the
# flood (an update rate against a calm run's). Then two pytest sessions side by side: the
# fault-injection cases, the 8 secured identities and the bridge's learner link
# (BESIDE_FILES: budgeted in seconds or episodes; they check delivery, not speed) beside
# the experiments and the other long cases (`long`: whole runs of several processes that
# make test leaves here). About 13 minutes side by side, against 22 in one session
# (2026-12-25).
LONG_CASES := (experiment or chaos or long) and not robot
BESIDE_FILES := tests/cbl/test_chaos.py tests/test_security.py tests/bridge/test_learner_link.py
test-long: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m robot --durations=5
	OMP_NUM_THREADS=1 $(PY) -m pytest tests/cbl/test_chaos.py -m chaos -k flood --durations=5
	@log=$$(mktemp); \
	OMP_NUM_THREADS=1 $(PY) -m pytest tests $(BESIDE_FILES:%=--ignore=%) -m "$(LONG_CASES)" --durations=10 >$$log 2>&1 & a=$$!; \
	OMP_NUM_THREADS=1 $(PY) -m pytest $(BESIDE_FILES) -m "$(LONG_CASES)" -k "not flood" --durations=10; b=$$?; \
	wait $$a; a=$$?; echo "--- beside it: the experiments and the long cases"; cat $$log; rm -f $$log; \
	test $$a -eq 0 && test $$b -eq 0

# The quick loop while editing (under a minute): SAC, replay, checkpoints, wire protocol,
# run settings, the learner over Zenoh, UR5 kinematics and collision model, the bridge
# against its stand-in controller; no simulator, no training, no emulator process (the
# chaos, experiment and robot cases and tests/ursim/ count as slow: tests/conftest.py).
test-fast: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests -m "not slow" --durations=10

bench: setup
	$(PY) -m pip install -q -e ".[bench]"  # stable-baselines3, the learner's reference in bench pipeline
	$(CBL) bench sim
	$(CBL) bench hap
	$(CBL) bench gmr
	$(CBL) bench pipeline

# Build (or take from the cache) the HAP roadmap of each task into $(OUT)/.
roadmaps: setup
	@mkdir -p $(OUT)
	@for t in $(TASKS); do $(CBL) hap build --task $$t --out $(OUT)/$$t.roadmap.npz || exit 1; done

clean:
	rm -rf $(OUT) $(DEMOS) .pytest_cache
