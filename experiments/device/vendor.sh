#!/usr/bin/env bash
# Copy the pure-Python packages the trainer imports but the GPU image lacks (2026-12-21: tyro;
# with it docstring_parser and typeguard; tensorboardX, tqdm and imageio for good measure) from
# .venv into .vendor/, to carry next to .snap/ and put LAST on the device's PYTHONPATH, so the
# image's own packages win wherever it has them:
#   export PYTHONPATH=/tmp/site:$PWD:$PWD/../.vendor    (inside .snap/, after the PREFIX line)
# Pure Python only: the image runs Python 3.12, this .venv may not.
set -eu
sp=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
rm -rf .vendor && mkdir .vendor
for m in tyro docstring_parser typeguard tensorboardX tqdm imageio; do
  [ -d "$sp/$m" ] || { echo "error: $m is not installed in .venv ($sp); run make install" >&2; exit 1; }
  cp -r "$sp/$m" .vendor/
done
find .vendor -name __pycache__ -prune -exec rm -rf {} +
grep -qx '/.vendor/' .git/info/exclude 2>/dev/null || echo '/.vendor/' >> .git/info/exclude
du -sh .vendor
