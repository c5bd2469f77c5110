# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Each creates .venv when missing, installs torch==2.13.0 (CPU) first, then the package
# with its dev and ray extras, the glTF validator (npm, when Node.js is there), and the
# Debian libraries Open3D needs.

VENV    ?= .venv
PYTHON  ?= python3
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
TORCH   := torch==2.13.0
# The Khronos glTF validator (npm), installed into $(VENV)/node for the animated-GLB tests.
GLTF_VALIDATOR := gltf-validator@2.0.0-dev.3.10
# Shared libraries Open3D loads, and the Debian packages that provide them.
SYSLIBS := libGL.so.1:libgl1 libEGL.so.1:libegl1 libgomp.so.1:libgomp1 libusb-1.0.so.0:libusb-1.0-0
# The desktop app's window under Xvfb: Open3D 0.20 draws only through Vulkan, here Mesa's CPU
# driver (lavapipe). Debian 12's Mesa 22.3 hung at random inside a frame; Mesa 25 from
# bookworm-backports did not, so the driver comes from there (20 smoke runs in a row passed).
BACKPORTS := /etc/apt/sources.list.d/cgen-tool-backports.sources

.PHONY: demo test fuzz test-blender bench sysdeps hand-asset dataset model clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)
	$(PY) -m pip install --quiet -e ".[dev,ray]"
	@if command -v npm >/dev/null 2>&1; then \
	  npm install --prefix $(VENV)/node --no-save --no-audit --no-fund --silent $(GLTF_VALIDATOR); \
	else echo "npm not found: the glTF validator tests will skip (install Node.js to run them)"; fi
	@touch $@

sysdeps:
	@missing=""; for pair in $(SYSLIBS); do lib=$${pair%%:*}; pkg=$${pair##*:}; \
	  ldconfig -p | grep -q "$$lib" || missing="$$missing $$pkg"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages for Open3D:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "Open3D needs these Debian packages; install them as root: apt-get install$$missing" >&2; exit 1; \
	  fi; \
	fi
	@if ! command -v Xvfb >/dev/null 2>&1 || ! dpkg-query -W -f='$${Version}' mesa-vulkan-drivers 2>/dev/null | grep -q bpo; then \
	  if [ "$$(id -u)" = 0 ] && grep -q bookworm /etc/os-release; then \
	    echo "installing Xvfb and Mesa's Vulkan driver (bookworm-backports) for the desktop app"; \
	    printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' > $(BACKPORTS); \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports \
	      xvfb xauth libvulkan1 mesa-vulkan-drivers >/dev/null; \
	  else \
	    echo "the desktop app's tests need Xvfb and a Vulkan driver: apt-get install xvfb libvulkan1 mesa-vulkan-drivers" >&2; \
	  fi; \
	fi

demo: $(STAMP) sysdeps
	$(VENV)/bin/cgen-tool demo --out out/demo

test: $(STAMP) sysdeps
	$(PY) -m pytest

# The fuzz suite with ten times the examples `make test` runs (about ten minutes).
fuzz: $(STAMP) sysdeps
	CGEN_FUZZ_PROFILE=fuzz $(PY) -m pytest tests/test_fuzz.py -p no:warnings --hypothesis-show-statistics

# Imports exported stages with Blender's own USD importer (bpy 4.2 in .venv-blender): metres
# with each naming preset, and a centimetre preset.
test-blender: $(STAMP) sysdeps
	PRESET=blender NAMING=cgen bash scripts/blender_check.sh
	PRESET=blender NAMING=mixamo bash scripts/blender_check.sh
	PRESET=maya NAMING=unreal bash scripts/blender_check.sh

bench: $(STAMP) sysdeps
	$(PY) bench/hand.py
	$(PY) bench/solver.py
	$(PY) bench/render.py
	$(PY) bench/generate.py

# The training data and the shipped model, rebuilt from scratch: 23 h of synthesis
# and about 3 h of training on 2 cores (14 epochs, 690-774 s each on free cores). Every step resumes where it stopped; rerun to continue.
# The synthesised grasps are also saved to checkpoints/ (committable, ~3 kB an object),
# training writes its last.pt / best.pt there (3.6 MB each) and the model report its generated
# grasps, so a fresh checkout continues a run instead of starting it again.
DATA ?= data
dataset: $(STAMP) sysdeps
	$(VENV)/bin/cgen-tool synth --out $(DATA)/synth --objects train:2199 --per-object 12 --workers 2 \
	  --checkpoint checkpoints/synth-train
	$(VENV)/bin/cgen-tool synth --out $(DATA)/synth_val --objects val --per-object 20 --workers 2 \
	  --checkpoint checkpoints/synth-val
	$(PY) scripts/dataset_report.py $(DATA)/synth --validation $(DATA)/synth_val

model: dataset
	$(VENV)/bin/cgen-tool maps $(DATA)/synth --out $(DATA)/maps.npz
	$(VENV)/bin/cgen-tool train --data $(DATA)/maps.npz --out checkpoints/train --epochs 14 --points 1024 \
	  --threads 2 --export model/contactgen_cpu.pt
	$(PY) scripts/model_report.py $(DATA)/synth_val --work checkpoints/model_eval

# Rebuild the shipped hand asset from anny (installed by the dev extras).
hand-asset: $(STAMP)
	$(PY) scripts/build_hand_asset.py --out model/hand_anny.npz

clean:
	rm -rf out .pytest_cache
