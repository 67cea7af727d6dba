#!/usr/bin/env bash
# Create .venv (if missing) with a Python >= 3.12 found on this machine and install the project.
# Idempotent: a second run with nothing changed returns in well under a second.
#   COMPVLA_EXTRAS  extras to install (default: all,dev; an edge host might use edge,sim,gateway)
#   COMPVLA_PYTHON  interpreter to use instead of searching
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv
EXTRAS="${COMPVLA_EXTRAS:-all,dev}"

ok_python() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }

find_python() {
  if [ -n "${COMPVLA_PYTHON:-}" ]; then
    ok_python "$COMPVLA_PYTHON" && { echo "$COMPVLA_PYTHON"; return 0; }
    echo "COMPVLA_PYTHON=$COMPVLA_PYTHON is not a Python >= 3.12" >&2; return 1
  fi
  # PATH first (3.12 before 3.13: lerobot 0.6 and torch are most at home on 3.12).
  local c
  for c in python3.12 python3.13 python3 python; do
    if command -v "$c" >/dev/null 2>&1 && ok_python "$c"; then command -v "$c"; return 0; fi
  done
  # Then pyenv's installed versions, 3.12.x newest first, then newer minors.
  if command -v pyenv >/dev/null 2>&1; then
    local root v
    root="$(pyenv root)"
    for v in $(ls "$root/versions" 2>/dev/null | grep -E '^3\.12\.[0-9]+$' | sort -t. -k3 -n -r) \
             $(ls "$root/versions" 2>/dev/null | grep -E '^3\.1[3-9]\.[0-9]+$' | sort -V); do
      if ok_python "$root/versions/$v/bin/python3"; then echo "$root/versions/$v/bin/python3"; return 0; fi
    done
  fi
  return 1
}

# lerobot decodes videos with torchcodec, which needs the system FFmpeg libraries.
ensure_ffmpeg() {
  case ",$EXTRAS," in *,all,*|*,policy,*|*,recorder,*) ;; *) return 0 ;; esac
  if ldconfig -p 2>/dev/null | grep -q 'libavutil\.so'; then return 0; fi
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing FFmpeg libraries (apt-get install ffmpeg) for video decoding"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null
  else
    echo "setup: warning: FFmpeg libraries not found; install ffmpeg (e.g. 'sudo apt-get install ffmpeg')" \
         "or use lerobot's video_backend=pyav" >&2
  fi
}

if [ ! -x "$VENV/bin/python" ] || ! ok_python "$VENV/bin/python"; then
  PY="$(find_python)" || { echo "setup: no Python >= 3.12 found (PATH, then pyenv). Install one, or set COMPVLA_PYTHON." >&2; exit 1; }
  echo "setup: creating $VENV with $PY ($("$PY" -V 2>&1))"
  rm -rf "$VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi

ensure_ffmpeg

stamp="$VENV/.compvla-installed"
want="$(cat pyproject.toml lerobot_policy_compvla/pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1) $EXTRAS"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing compvla[$EXTRAS] into $VENV (first time: several GB, a few minutes)"
  "$VENV/bin/python" -m pip install --progress-bar off -q -e ".[$EXTRAS]"
  case ",$EXTRAS," in
    *,all,*|*,policy,*)  # lerobot-train --policy.type=compvla finds the policy through this plugin
      "$VENV/bin/python" -m pip install --progress-bar off -q --no-deps -e ./lerobot_policy_compvla ;;
  esac
  # The controller's compiled tick (numba, cached on disk: the law, the safety layer, the
  # scheduler): compile it once here, not in the first service or test that imports it
  # (~60 s on two cores).
  if "$VENV/bin/python" -c "import numba" >/dev/null 2>&1; then
    echo "setup: compiling the controller's tick (numba cache)"
    "$VENV/bin/python" -c "import services.controller.tick_compiled" || echo "setup: warning: numba compile failed" >&2
  fi
  echo "$want" > "$stamp"
fi
