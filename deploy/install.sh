#!/usr/bin/env bash
# Install the vision server on the field PC: a service user, the code and its virtualenv under
# /opt/vision-server, the configuration under /etc/vision-server (kept if it exists), the
# systemd unit and the udev rule. Run from a checkout as root: sudo deploy/install.sh
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
prefix=/opt/vision-server
python="${PYTHON:-python3}"

"$python" - <<'PY'
import sys
if sys.version_info < (3, 11):
    sys.exit(f"install.sh: Python 3.11 or newer is needed, found {sys.version.split()[0]}")
PY
id vision >/dev/null 2>&1 || useradd --system --home /var/lib/vision-server --shell /usr/sbin/nologin vision
usermod -a -G video,dialout vision

mkdir -p "$prefix"
cp -r "$here"/pyproject.toml "$here"/README.md "$here"/vision_server "$here"/calib "$here"/deploy "$prefix"/
[ -d "$prefix/.venv" ] || "$python" -m venv "$prefix/.venv"
"$prefix/.venv/bin/pip" install -q --upgrade "$prefix"

mkdir -p /etc/vision-server
if [ ! -f /etc/vision-server/vision-server.toml ]; then
  sed -e 's|^dir = "models"|dir = "/var/lib/vision-server/models"|' \
    "$here/deploy/vision-server.toml" > /etc/vision-server/vision-server.toml
  echo "install.sh: wrote /etc/vision-server/vision-server.toml: set source.spec, the camera height and zenoh.listen for your field"
fi
"$prefix/.venv/bin/vision-server" config --config /etc/vision-server/vision-server.toml >/dev/null
# Compile the detector's kernels once now, into the cache the service reads (see the unit).
mkdir -p /var/lib/vision-server/numba-cache
NUMBA_CACHE_DIR=/var/lib/vision-server/numba-cache "$prefix/.venv/bin/python" -c \
  "from vision_server.detect import kernels; kernels.warm_up()"
chown -R vision:vision /var/lib/vision-server

install -m 0644 "$here/deploy/vision-server.service" /etc/systemd/system/vision-server.service
install -m 0644 "$here/deploy/99-vision-server.rules" /etc/udev/rules.d/99-vision-server.rules
udevadm control --reload 2>/dev/null && udevadm trigger 2>/dev/null || true
systemctl daemon-reload
systemctl enable vision-server.service
echo "install.sh: installed. Start with: systemctl start vision-server; follow with: journalctl -fu vision-server"
