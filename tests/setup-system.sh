#!/usr/bin/env bash
# Installs the Debian packages the tests need when they are missing (idempotent): as root
# directly, otherwise through passwordless sudo; else names what is missing and fails.
set -euo pipefail
need=()
python3 -m venv --help >/dev/null 2>&1 || need+=(python3-venv)
command -v promtool >/dev/null 2>&1 || need+=(prometheus)
command -v openssl >/dev/null 2>&1 || need+=(openssl)
ls /usr/share/vulkan/icd.d/lvp_icd.*.json >/dev/null 2>&1 || need+=(mesa-vulkan-drivers)
ldconfig -p 2>/dev/null | grep -q 'libvulkan.so.1' || need+=(libvulkan1)
command -v cc >/dev/null 2>&1 || need+=(build-essential)
# The container test (tests/deploy/test_container.py): podman with runc, and mmdebstrap for
# the base image where no registry is reachable.
command -v podman >/dev/null 2>&1 || need+=(podman)
command -v runc >/dev/null 2>&1 || need+=(runc)
# `podman kube play` (tests/deploy/test_kube_play.py): the pod's pause process (a Recommends of
# podman, which --no-install-recommends leaves out).
[ -x /usr/libexec/podman/catatonit ] || need+=(catatonit)
command -v mmdebstrap >/dev/null 2>&1 || need+=(mmdebstrap)
command -v curl >/dev/null 2>&1 || need+=(curl)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
  sudo=()
elif sudo -n true 2>/dev/null; then
  sudo=(sudo -n)
else
  echo "tests/setup-system.sh: missing Debian packages: ${need[*]} (run as root or install them)" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get update -q
"${sudo[@]}" apt-get install -y -q --no-install-recommends "${need[@]}"
