#!/bin/bash
# tools/rig/vcan_setup.sh [IFACE] - bring up a virtual SocketCAN interface (default vcan0).
#
# Idempotent: an existing interface is only set up (again); nothing is deleted. Needs root
# (or CAP_NET_ADMIN) and a kernel with the vcan module. Then, in three terminals:
#   python -m ecu   -i socketcan -c vcan0
#   python -m plant -i socketcan -c vcan0
#   candump vcan0 | python -m cantools decode dbc/powertrain.dbc
# and a recorded log replays with  canplayer -I plant.log vcan0=<interface in the file>.
# Exit status: 0 = IFACE is up; 1 = not root / no vcan in this kernel / ip failed.
set -u
IFACE=${1:-vcan0}

if ip link show dev "$IFACE" >/dev/null 2>&1; then
    ip link show dev "$IFACE" | grep -q 'link/can' \
        || { echo "vcan_setup: $IFACE exists but is not a CAN interface" >&2; exit 1; }
else
    if [ "$(id -u)" != 0 ]; then
        echo "vcan_setup: creating $IFACE needs root (sudo $0 $IFACE)" >&2
        exit 1
    fi
    # vcan may be built in (no module) or already loaded: only a failing 'ip link add' counts
    modprobe vcan 2>/dev/null || true
    if ! ip link add dev "$IFACE" type vcan 2>/dev/null; then
        # a concurrent run may have created it in between
        ip link show dev "$IFACE" >/dev/null 2>&1 || {
            echo "vcan_setup: cannot create $IFACE: this kernel has no vcan support" \
                 "(modprobe vcan failed; on a machine without SocketCAN use" \
                 "../shared/tools/run-in-vcan-vm)" >&2
            exit 1
        }
    fi
fi
if ! ip link show dev "$IFACE" | grep -q '[<,]UP[,>]'; then
    ip link set up dev "$IFACE" || { echo "vcan_setup: cannot set $IFACE up" >&2; exit 1; }
fi
echo "vcan_setup: $IFACE is up"
