#!/usr/bin/env bash
# The test command of the README: installs Mesa's software Vulkan driver when no Vulkan driver is
# present (a machine without a GPU), then runs the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."

have_vulkan_driver() {
  compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null &&
    compgen -G '/usr/lib/*/libvulkan.so.1' >/dev/null
}

if ! have_vulkan_driver; then
  echo "tests/run.sh: no Vulkan driver found; installing Mesa's software driver (lavapipe)"
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq mesa-vulkan-drivers libvulkan1
fi

# lavapipe's window-system code complains when XDG_RUNTIME_DIR is unset; give it a private one.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  export XDG_RUNTIME_DIR
  XDG_RUNTIME_DIR=$(mktemp -d)
  chmod 700 "$XDG_RUNTIME_DIR"
fi

cargo test --locked "$@"
