#!/usr/bin/env bash
# Fetches onnxruntime's shared library from the pinned PyPI `onnxruntime` wheel into
# `.onnxruntime/` (git-ignored), checking the wheel's sha256. Idempotent: a second run with the
# library in place does nothing. The `ort` backend loads `.onnxruntime/libonnxruntime.so`
# (or the file named by ORT_DYLIB_PATH).
set -euo pipefail
cd "$(dirname "$0")/.."

VERSION=1.23.2
case "$(uname -s)-$(uname -m)" in
  Linux-x86_64)
    PLATFORM=manylinux_2_28_x86_64
    WHEEL=onnxruntime-1.23.2-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl
    SHA256=da44b99206e77734c5819aa2142c69e64f3b46edc3bd314f6a45a932defc0b3e ;;
  Linux-aarch64)
    PLATFORM=manylinux_2_28_aarch64
    WHEEL=onnxruntime-1.23.2-cp311-cp311-manylinux_2_27_aarch64.manylinux_2_28_aarch64.whl
    SHA256=bbfd2fca76c855317568c1b36a885ddea2272c13cb0e395002c402f2360429a6 ;;
  *)
    echo "setup-onnxruntime: no pinned wheel for $(uname -s)-$(uname -m);" \
      "install onnxruntime $VERSION yourself and set ORT_DYLIB_PATH to its shared library" >&2
    exit 1 ;;
esac

DEST=.onnxruntime
LIB="$DEST/libonnxruntime.so.$VERSION"
if [ -f "$LIB" ] && [ -L "$DEST/libonnxruntime.so" ]; then
  echo "onnxruntime $VERSION: $LIB (already set up)"
  exit 0
fi

mkdir -p "$DEST"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
# The wheel is chosen by platform, not by the local Python: the library inside does not depend
# on the interpreter.
python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
  --platform "$PLATFORM" --python-version 3.11 --implementation cp --abi cp311 \
  "onnxruntime==$VERSION" -d "$TMP"
if [ ! -f "$TMP/$WHEEL" ]; then
  echo "setup-onnxruntime: pip did not fetch $WHEEL (got: $(ls "$TMP"))" >&2
  exit 1
fi
FOUND="$(sha256sum "$TMP/$WHEEL" | cut -d' ' -f1)"
if [ "$FOUND" != "$SHA256" ]; then
  echo "setup-onnxruntime: sha256 mismatch for $WHEEL: expected $SHA256, found $FOUND" >&2
  exit 1
fi
python3 - "$TMP/$WHEEL" "$DEST" "$VERSION" <<'PY'
import sys, zipfile, os
wheel, dest, version = sys.argv[1:]
name = f"onnxruntime/capi/libonnxruntime.so.{version}"
with zipfile.ZipFile(wheel) as z:
    with z.open(name) as src, open(os.path.join(dest, os.path.basename(name)), "wb") as out:
        out.write(src.read())
PY
ln -sf "libonnxruntime.so.$VERSION" "$DEST/libonnxruntime.so"
echo "onnxruntime $VERSION: $LIB (sha256 of $WHEEL checked)"
