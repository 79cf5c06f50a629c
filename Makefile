# One command sets everything up and runs the main job; one runs the tests.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export RERUN_ANALYTICS := false
export MPLBACKEND := Agg

.PHONY: setup demo demo-calibrated test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/tdscr follow planners/paper_path.toml

# The same path after closing the loop with data: excite the plant (its own noise seed),
# calibrate the description on what was measured, follow with the calibrated description.
demo-calibrated: $(STAMP)
	mkdir -p logs/calibration
	$(BIN)/tdscr simulate models/plants/default.toml --excite 240 --seed 11 --out logs/calibration/data.csv
	$(BIN)/tdscr calibrate logs/calibration/data.csv --model models/paper_prototype.toml --out logs/calibration
	$(BIN)/tdscr follow planners/paper_path.toml --model logs/calibration/model.toml

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/tdscr bench

clean:
	rm -rf $(VENV) build *.egg-info
