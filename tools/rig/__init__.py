"""Rig support: the plant and the ECU as OS processes (procs), the real-SocketCAN check
(vcan_check, vcan_setup.sh) and the one in-process fake bus (replay_bus.ReplayBus)."""
