#!/usr/bin/env bash
# Installs what the build and tests need, skipping what is already there:
# the Cortex-M target for rustup, QEMU for the firmware test, binutils for section sizes.
set -euo pipefail

if ! rustup target list --installed | grep -qx thumbv7em-none-eabihf; then
  echo "setup: adding rustup target thumbv7em-none-eabihf"
  rustup target add thumbv7em-none-eabihf
fi

need=()
command -v qemu-system-arm >/dev/null || need+=(qemu-system-arm)
command -v arm-none-eabi-size >/dev/null || need+=(binutils-arm-none-eabi)
if [ ${#need[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  echo "setup: installing ${need[*]} with apt-get"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need[@]}" >/dev/null
fi
