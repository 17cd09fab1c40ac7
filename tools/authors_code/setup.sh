#!/usr/bin/env bash
# Build the Python 3.10 venv that runs the CROP authors' own code.
#
#   tools/authors_code/setup.sh VENV_DIR
#
# Needs pyenv's 3.10.13 (the authors' code targets Python 3.10). Nothing of
# the authors' repository is installed: it is run from its own checkout
# (see run_authors.py). Safe to rerun: a finished venv is kept.
set -euo pipefail
VENV=${1:?usage: setup.sh VENV_DIR}
if [[ -f "$VENV/.authors_ready" ]]; then echo "venv ready: $VENV"; exit 0; fi

PY=${PYTHON310:-$(PYENV_VERSION=3.10.13 pyenv which python3.10)}
"$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install --disable-pip-version-check)

# gym 0.19.0's setup.py has metadata that newer setuptools rejects.
"${PIP[@]}" 'pip<24.1' 'setuptools<58' 'wheel<0.38'
"${PIP[@]}" --no-build-isolation 'gym==0.19.0'

# CPU torch: the CPU index first, PyPI's pin if that index cannot be reached.
TORCH=${TORCH_PIN:-torch==1.12.1}
"${PIP[@]}" --index-url https://download.pytorch.org/whl/cpu "$TORCH" \
  || "${PIP[@]}" "$TORCH"

"${PIP[@]}" 'stable-baselines3==1.4.0' 'numpy<1.24' pycolab scipy parse \
  tensorboard 'protobuf<4' 'moviepy<2' 'pillow<10' plotly pandas tqdm
"$VENV/bin/python" -c 'import gym, torch, stable_baselines3, pycolab, tensorboard; print("gym", gym.__version__, "torch", torch.__version__, "sb3", stable_baselines3.__version__)'
touch "$VENV/.authors_ready"
