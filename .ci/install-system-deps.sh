#!/usr/bin/env bash
# System libraries for the real-OpenGL checks (Mesa llvmpipe through EGL, headless): installed only
# when missing, so a fresh Debian/Ubuntu machine needs nothing by hand. Without root or apt it says
# what to install and carries on (the GL tests then fail with that message; they never skip).
set -euo pipefail
have() { ldconfig -p 2>/dev/null | grep -q "$1"; }
missing=()
have 'libEGL.so.1' || missing+=(libegl1)
have 'libGLESv2.so.2' || missing+=(libgles2)
ls /usr/lib/*/dri/swrast_dri.so /usr/lib/*/dri/llvmpipe_dri.so /usr/lib/*/dri/libdril_dri.so >/dev/null 2>&1 \
    || missing+=(libgl1-mesa-dri)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing ${missing[*]} (headless OpenGL for the shader checks)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
else
    echo "warning: missing system packages ${missing[*]} (Debian names); the OpenGL export checks need them" >&2
fi
