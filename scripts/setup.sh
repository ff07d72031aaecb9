#!/usr/bin/env bash
# Installs what the build and tests need, skipping what is already there:
# the Cortex-M target for rustup, QEMU for the firmware test, binutils for section sizes,
# Slurm (slurmctld, slurmd, sbatch) for the sweep's cluster test, can-utils (log2asc), Mesa's
# EGL for the video, cantools (PyPI, in the venv) as the reference encoder of the DBC
# signal test, and maturin and pytest (PyPI, in the venv) for the Python package.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! rustup target list --installed | grep -qx thumbv7em-none-eabihf; then
  echo "setup: adding rustup target thumbv7em-none-eabihf"
  rustup target add thumbv7em-none-eabihf
fi

need=()
command -v qemu-system-arm >/dev/null || need+=(qemu-system-arm)
command -v arm-none-eabi-size >/dev/null || need+=(binutils-arm-none-eabi)
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || need+=(fonts-dejavu-core)  # plot labels
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
command -v slurmctld >/dev/null || need+=(slurm-wlm)  # host-train's sweep test: a real single-node Slurm
command -v log2asc >/dev/null || need+=(can-utils)    # the candump log test runs log2asc
# run --video renders headless through Mesa's EGL and its software rasteriser (no GPU, no X).
compgen -G '/usr/lib/*/libEGL.so.1' >/dev/null || need+=(libegl1)
compgen -G '/usr/lib/*/libEGL_mesa.so.0' >/dev/null || need+=(libegl-mesa0)
compgen -G '/usr/lib/*/dri/swrast_dri.so' >/dev/null || need+=(libgl1-mesa-dri)
if [ ${#need[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  echo "setup: installing ${need[*]} with apt-get"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need[@]}" >/dev/null
fi

# MuJoCo 3.17.0 (from the PyPI wheel) and gymnasium 1.4 (task XML files, reference tests),
# in a project-local virtualenv; the link folder holds the two names mujoco-rs and the loader
# need. .cargo/config.toml points MUJOCO_DYNAMIC_LINK_DIR and DA_MUJOCO_ASSETS here.
deps="$(pwd)/.deps"
marker="$deps/.mujoco-3.17.0-gymnasium-1.4.0"
if [ ! -f "$marker" ]; then
  echo "setup: installing mujoco==3.17.0 and gymnasium[mujoco]==1.4.0 into .deps/venv"
  python3 -m venv "$deps/venv"
  "$deps/venv/bin/pip" install -q --disable-pip-version-check "mujoco==3.17.0" "gymnasium[mujoco]==1.4.0"
  mj=$("$deps/venv/bin/python" -c 'import mujoco, os; print(os.path.dirname(mujoco.__file__))')
  gym=$("$deps/venv/bin/python" -c 'import gymnasium, os; print(os.path.dirname(gymnasium.__file__))')
  rm -rf "$deps/mujoco-lib" "$deps/gym-assets"
  mkdir -p "$deps/mujoco-lib"
  cp "$mj/libmujoco.so.3.17.0" "$deps/mujoco-lib/libmujoco.so.3.17.0"
  ln -s libmujoco.so.3.17.0 "$deps/mujoco-lib/libmujoco.so"
  cp -r "$gym/envs/mujoco/assets" "$deps/gym-assets"
  touch "$marker"
fi

# maturin (the Python package's build backend: `pip install firmware-sim/python`) and pytest
# (its tests in scripts/test.sh).
if [ ! -f "$deps/.maturin-1.16.0-pytest-8.3.4" ]; then
  echo "setup: installing maturin==1.16.0 and pytest==8.3.4 into .deps/venv"
  "$deps/venv/bin/pip" install -q --disable-pip-version-check "maturin==1.16.0" "pytest==8.3.4"
  touch "$deps/.maturin-1.16.0-pytest-8.3.4"
fi

# cantools: the reference for the DBC signal encoding test (firmware-sim/tests/dbc.rs).
if [ ! -f "$deps/.cantools-45.1.0" ]; then
  echo "setup: installing cantools==45.1.0 into .deps/venv"
  "$deps/venv/bin/pip" install -q --disable-pip-version-check "cantools==45.1.0"
  touch "$deps/.cantools-45.1.0"
fi
