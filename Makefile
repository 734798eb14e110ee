# Every target creates .venv on a fresh machine before it runs.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed
OUT     ?= outputs/demo

.PHONY: demo demo-local test bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	# The CPU build of torch first: anything later that asks for torch then finds it satisfied. Every install
	# takes its versions from constraints.txt, like the images (deploy/Dockerfile).
	$(PIP) install -q -c constraints.txt torch==2.13.0
	$(PIP) install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

# The closed loop as services over Zenoh (deploy/sim.yaml): progress, the final IoU, logs under $(OUT)/logs.
demo: $(STAMP)
	.venv/bin/d3f up --config deploy/sim.yaml --episode --logs $(OUT)/logs --timeout 900

# The one-process pipeline on one frame set: fused field, keypoints, meshes, a rerun recording under $(OUT).
demo-local: $(STAMP)
	.venv/bin/d3f demo --out $(OUT)

# Three workers, one test file each at a time: most tests wait on service processes, sockets or the simulated
# arm's clock, so three files keep the two cores of a small machine busy (measured here at 591 tests: 313 s against 410 s
# with two workers). TEST_WORKERS=0 runs them one after another.
TEST_WORKERS ?= 3
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

bench: $(STAMP)
	.venv/bin/d3f bench all

clean:
	rm -rf .venv outputs build *.egg-info
