#!/usr/bin/env bash
# Mitsuba's llvm_ad_rgb variant needs LLVM 19 (drjit picks LLVM 15 by default, which crashes).
# Installs Debian's libllvm19 when it is missing and prints the path of libLLVM.so.19.1.
set -euo pipefail
find_lib() { dpkg -L libllvm19 2>/dev/null | grep -E '/libLLVM\.so\.19\.1$' | head -n 1; }
lib=$(find_lib || true)
if [ -z "$lib" ]; then
  echo "libllvm19 is missing: installing it with apt-get" >&2
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >&2
  lib=$(find_lib)
fi
[ -n "$lib" ] || { echo "libllvm19 installed but libLLVM.so.19.1 not found" >&2; exit 1; }
echo "$lib"
