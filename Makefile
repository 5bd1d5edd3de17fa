# Entry points. Every target creates the virtual environment it needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
STUBS := roboeye/v1/roboeye_pb2.py

.PHONY: install proto run test lint clean bench

install: $(STAMP) $(STUBS)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0  # the CPU build; an unpinned torch pulls CUDA
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

proto: $(STUBS)

$(STUBS): proto/roboeye/v1/roboeye.proto $(STAMP)
	$(PY) -m grpc_tools.protoc -Iproto --python_out=. --pyi_out=. --grpc_python_out=. proto/roboeye/v1/roboeye.proto
	touch roboeye/v1/__init__.py

run: install
	$(PY) -m roboeye.demo_run --workdir demo

test: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) roboeye/v1 demo .pytest_cache

bench: install
	$(PY) -m bench.run $(if $(QUICK),--quick,)
