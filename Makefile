# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench fuzz lint install sysdeps clean

# System packages the tests need: PortAudio (`cuas capture`, `cuas devices`) and a JACK
# server (the capture tests play audio through `jackd -d dummy`), and Chromium (the `cuas
# view` page is tested in headless Chromium). Installed with apt-get
# when this runs as root on a Debian/Ubuntu machine and one is missing; otherwise one line
# says what is missing and set-up goes on (those tests then skip, saying why).
SYSPKGS := libportaudio2 jackd2 chromium

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade "pip>=23,<27"

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -e ".[train,dev]"
	touch $(STAMP)

sysdeps:
	@missing=$$(for p in $(SYSPKGS); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null \
	    | grep -q "ok installed" || echo $$p; done | xargs); \
	if [ -z "$$missing" ]; then echo "system packages present: $(SYSPKGS)"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing system packages: $$missing"; \
	    { DEBIAN_FRONTEND=noninteractive apt-get update -q \
	      && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
	         $$missing; } >/tmp/cuas-apt.log 2>&1 \
	    && echo "installed: $$missing" \
	    || echo "apt-get could not install $$missing (see /tmp/cuas-apt.log); the JACK capture and browser tests will skip"; \
	else echo "system packages missing: $$missing (not root or no apt-get; the JACK capture tests will skip; apt-get install $$missing installs them)"; fi

install: sysdeps $(STAMP)

demo: $(STAMP)
	$(PY) -m sim_harness.eval.demo

test: sysdeps $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m cuas.bench

# Long fuzz of the wire decoder (1 000 000 inputs) and site.toml (10 000 mutations); not part
# of `make test` or CI. Figures: docs/live.md "Fuzz".
fuzz: $(STAMP)
	nice $(PY) -m sim_harness.bench.fuzz

lint: $(STAMP)
	$(VENV)/bin/ruff check cuas gcs_plugin adapters sim_harness models tests
	$(VENV)/bin/mypy cuas gcs_plugin adapters sim_harness models

clean:
	rm -rf $(VENV) build *.egg-info
