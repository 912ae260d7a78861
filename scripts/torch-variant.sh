#!/usr/bin/env bash
# Prints the libtorch variant this machine builds against (docs/design/libtorch.md §3.3):
#   MD4ALL_TORCH=cpu | cu130   that variant;
#   MD4ALL_TORCH=auto or unset cu130 when an NVIDIA driver is loaded, else cpu.
# A loaded driver is the file MD4ALL_DRIVER_FILE (default /proc/driver/nvidia/version, which the
# NVIDIA kernel module creates); without MD4ALL_DRIVER_FILE, a working `nvidia-smi -L` counts too.
set -euo pipefail

choice="${MD4ALL_TORCH:-auto}"
case "$choice" in
  cpu | cu130) echo "$choice" ;;
  auto)
    if [ -e "${MD4ALL_DRIVER_FILE:-/proc/driver/nvidia/version}" ]; then
      echo cu130
    elif [ -z "${MD4ALL_DRIVER_FILE:-}" ] && command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
      echo cu130
    else
      echo cpu
    fi
    ;;
  *)
    echo "torch-variant: MD4ALL_TORCH=$choice: use cpu, cu130 or auto" >&2
    exit 1
    ;;
esac
