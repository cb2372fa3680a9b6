# The two entry points (README): `make demo` and `make test`. Both set everything up first.
VENV    := .venv
PY      := $(VENV)/bin/python
CBL     := $(VENV)/bin/cbl
STAMP   := $(VENV)/.cbl-installed
TASKS   := CBL-DrawerPull-v0 CBL-CubePushSimple-v0 CBL-CubePushDifficult-v0
OUT     ?= out
DEMOS   ?= demos
NUM     ?= 30

.PHONY: setup demo test bench roadmaps clean

setup: $(STAMP)

$(STAMP): pyproject.toml deploy/setup.sh deploy/setup-vulkan.sh
	bash deploy/setup.sh
	touch $(STAMP)

# Render each task, record NUM demonstrations of it and replay one into a GIF.
demo: setup
	@mkdir -p $(OUT)
	@for t in $(TASKS); do \
	  $(CBL) render --task $$t --seed 0 --out $(OUT)/$$t.png || exit 1; \
	  $(CBL) demos --task $$t --num $(NUM) --seed 0 --out $(DEMOS)/$$t || exit 1; \
	  $(CBL) replay --traj $(DEMOS)/$$t --episode 0 --out $(OUT)/$$t.gif || exit 1; \
	done
	@echo "pictures in $(OUT)/, demonstrations in $(DEMOS)/"

test: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest tests

bench: setup
	$(CBL) bench sim
	$(CBL) bench hap
	$(CBL) bench gmr

# Build (or take from the cache) the HAP roadmap of each task into $(OUT)/.
roadmaps: setup
	@mkdir -p $(OUT)
	@for t in $(TASKS); do $(CBL) hap build --task $$t --out $(OUT)/$$t.roadmap.npz || exit 1; done

clean:
	rm -rf $(OUT) $(DEMOS) .pytest_cache
