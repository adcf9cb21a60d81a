#!/usr/bin/env bash
# Mesa "lavapipe" (CPU Vulkan) from Debian's bookworm-backports, unpacked into a project cache
# folder without touching the system: SAPIEN / ManiSkill need Mesa >= 25 to find a device.
# Prints the environment to export (VK_ICD_FILENAMES, LD_LIBRARY_PATH, MS_SKIP_ASSET_DOWNLOAD_PROMPT).
# Usage: eval "$(scripts/setup_vulkan.sh)"      (cache: ${CBF_CACHE:-.cache}/vulkan)
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE=$(realpath -m "${CBF_CACHE:-.cache}/vulkan")
ICD="$CACHE/lvp_icd.json"
if [ ! -f "$ICD" ]; then
  mkdir -p "$CACHE/apt/lists/partial" "$CACHE/apt/archives/partial" "$CACHE/root"
  # a private sources list from the machine's own Debian mirror (the URIs: line), for backports
  uri=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
  if [ -z "$uri" ]; then
    uri=$(awk '$1 == "deb" && $0 !~ /security/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
  fi
  [ -n "$uri" ] || { echo "no Debian mirror found in /etc/apt" >&2; exit 1; }
  echo "deb $uri bookworm-backports main" > "$CACHE/apt/sources.list"
  opts=(-o "Dir::Etc::SourceList=$CACHE/apt/sources.list" -o "Dir::Etc::SourceParts=-"
        -o "Dir::State::Lists=$CACHE/apt/lists" -o "Dir::Cache=$CACHE/apt" -o "Debug::NoLocking=1")
  apt-get "${opts[@]}" update -qq >&2
  # its libraries (libLLVM-15, libdrm, xcb) are the ones Debian 12 already has
  (cd "$CACHE" && apt-get "${opts[@]}" download -qq mesa-vulkan-drivers/bookworm-backports >&2)
  for deb in "$CACHE"/*.deb; do dpkg-deb -x "$deb" "$CACHE/root"; done
  lib=$(find "$CACHE/root" -name libvulkan_lvp.so | head -n 1)
  [ -n "$lib" ] || { echo "libvulkan_lvp.so not found in the unpacked packages" >&2; exit 1; }
  if ldd "$lib" | grep -q "not found"; then
    echo "libvulkan_lvp.so misses libraries:" >&2; ldd "$lib" | grep "not found" >&2
  fi
  printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "%s", "api_version": "1.3.0"}}\n' "$lib" > "$ICD"
fi
libdir=$(dirname "$(find "$CACHE/root" -name libvulkan_lvp.so | head -n 1)")
echo "export VK_ICD_FILENAMES=$ICD"
echo "export LD_LIBRARY_PATH=$libdir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
echo "export MS_SKIP_ASSET_DOWNLOAD_PROMPT=1"
