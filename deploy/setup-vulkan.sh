#!/usr/bin/env bash
# Make a Vulkan device available to SAPIEN/ManiSkill on this host.
#
# SAPIEN needs a Vulkan device even for physics-only use (ManiSkill's scene builders create
# render materials). With an NVIDIA GPU the driver provides one and this script does nothing.
# On a GPU-less Debian 12 host, Debian's own Mesa 22.3 lavapipe is too old (it lacks
# VK_KHR_external_semaphore_fd), so we install Mesa 25 lavapipe from bookworm-backports.
#
# Idempotent: it first asks SAPIEN (when PYTHON is given and has sapien) or vulkan loader
# whether a device already works, and exits early if so.
#
# Usage: deploy/setup-vulkan.sh [PYTHON]
set -euo pipefail

PY="${1:-}"
say() { echo "[setup-vulkan] $*"; }

has_device() {
  if [ -n "$PY" ] && "$PY" -c "import sapien" 2>/dev/null; then
    "$PY" - <<'PY' 2>/dev/null
import sys, sapien
try:
    sapien.render.RenderSystem()
except Exception:
    sys.exit(1)
PY
    return $?
  fi
  # Without sapien, look for a new-enough lavapipe ICD or an NVIDIA ICD.
  ls /usr/share/vulkan/icd.d/nvidia_icd*.json /etc/vulkan/icd.d/nvidia_icd*.json >/dev/null 2>&1 && return 0
  if dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | grep -Eq '^(2[4-9]|[3-9][0-9])\.'; then
    dpkg-query -W -f='${Status}' libvulkan1 2>/dev/null | grep -q "install ok installed" && return 0
  fi
  return 1
}

if has_device; then
  say "a working Vulkan device is already present; nothing to do"
  exit 0
fi

if ! [ -f /etc/debian_version ] || ! grep -q '^12' /etc/debian_version; then
  say "no working Vulkan device, and this is not Debian 12: install a Vulkan driver (GPU driver or Mesa >= 24 lavapipe) by hand" >&2
  exit 1
fi

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"

if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  # Reuse the URIs of the machine's existing Debian source (mirrors differ between hosts).
  uri=$(grep -hE '^URIs:' /etc/apt/sources.list.d/debian.sources 2>/dev/null | grep -v security | head -n1 | awk '{print $2}')
  [ -n "$uri" ] || uri=$(grep -hE '^deb ' /etc/apt/sources.list 2>/dev/null | grep -v security | head -n1 | awk '{print $2}')
  if [ -z "$uri" ]; then
    # No Debian source on this machine to copy: which mirror it may use is the admin's call.
    say "no Debian apt source found to take the mirror from; add one, e.g. the line" >&2
    say "  deb http://deb.debian.org/debian bookworm-backports main" >&2
    say "to /etc/apt/sources.list.d/bookworm-backports.list (with your mirror), then run this again" >&2
    exit 1
  fi
  say "adding the bookworm-backports suite from $uri"
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$uri" \
    | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.sources >/dev/null
fi

say "installing Mesa lavapipe (mesa-vulkan-drivers) and the Vulkan loader from bookworm-backports"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
say "done: $(dpkg-query -W -f='mesa-vulkan-drivers ${Version}' mesa-vulkan-drivers)"
