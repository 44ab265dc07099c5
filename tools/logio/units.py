"""Signal roles of tools.analyze: which DBC signal plays which role, in which unit.

``resolve_roles(db, maps, units)`` maps the roles (engine_speed, motor_speed, motor_torque;
optional fuel_injection, damper_torque_true) to DBC signals: the contract signals when the
DBC has them, overridden by ``--map ROLE=MESSAGE.SIGNAL``; unknown names give the near matches.
``Extract`` decodes the role signals of log chunks at once (tools.logio.bulkdecode) into SI units.
Unit strings → factors to the estimator's units (rad/s, N·m):

``factor(kind, unit)`` returns the multiplier that turns a physical value in ``unit`` into
rad/s (kind ``"speed"``) or N·m (kind ``"torque"``); ``None`` when the unit is unknown or
missing.  Spellings are normalised first: case-insensitive (except the SI prefixes m/M in
torques), separators ``· . * - _`` and spaces removed, ``⁻¹ ^-1 -1`` read as ``/``.  A unit
may carry a numeric prefix factor (``"0.5 Nm"``, ``"100*Nm"``), e.g. for a torque in % of a
reference given with ``--unit motor_torque=4.2*Nm``.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import re
from collections import Counter

import numpy as np

from dbc.errors import UsageError

RPM = 2.0 * math.pi / 60.0   # rad/s per rpm (the same constant as ecu.frames)

_SPEED = {
    **dict.fromkeys(("rpm", "1/min", "u/min", "r/min", "rev/min", "revs/min", "upm", "min",
                     "tr/min", "omin"), RPM),
    **dict.fromkeys(("krpm", "1000rpm"), 1000.0 * RPM),
    **dict.fromkeys(("rad/s", "rad/sec", "rads"), 1.0),
    **dict.fromkeys(("hz", "rev/s", "rps", "1/s", "r/s", "u/s", "revs/s"), 2.0 * math.pi),
    **dict.fromkeys(("deg/s", "°/s", "grad/s"), math.pi / 180.0),
}
_TORQUE = {
    **dict.fromkeys(("nm", "newtonmeter", "newtonmetre", "newtonmeters", "newtonmetres"), 1.0),
    "knm": 1e3, "danm": 10.0, "dnm": 0.1, "ncm": 0.01, "nmm": 1e-3,
    **dict.fromkeys(("lbft", "ftlb", "lbfft", "ftlbf", "poundfoot", "poundfeet"), 1.3558179483314004),
    **dict.fromkeys(("lbin", "inlb", "lbfin", "inlbf"), 0.1129848290276167),
    **dict.fromkeys(("kgm", "kgfm", "mkg", "mkgf"), 9.80665),
}
_TORQUE_CASED = {"mNm": 1e-3, "MNm": 1e6, "µNm": 1e-6, "uNm": 1e-6}
_NUMBER = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*\*?\s*(\S.*)$")
KNOWN = {"speed": "rpm, 1/min, U/min, min-1, rev/min, krpm, rad/s, Hz (rev/s), deg/s",
         "torque": "Nm, N·m, N.m, kNm, daNm, dNm, Ncm, Nmm, mNm, lbf·ft, lbf·in, kgf·m"}


def _squash(unit: str) -> str:
    u = unit.strip().replace("⁻¹", "^-1").replace("^-1", "-1")
    u = re.sub(r"(min|s|sec)-1$", r"/\1", u)          # min-1 → /min, s-1 → /s
    return re.sub(r"[\s·.*\-_⋅]", "", u)


def factor(kind: str, unit: str | None) -> float | None:
    """Multiplier to rad/s (speed) or N·m (torque); None if ``unit`` is unknown or missing."""
    if not unit or not unit.strip():
        return None
    scale, m = 1.0, _NUMBER.match(unit)
    if m:
        scale, unit = float(m.group(1)), m.group(2)
    u = _squash(unit)
    if u.startswith("/"):
        u = "1" + u
    if kind == "torque" and u in _TORQUE_CASED:
        return scale * _TORQUE_CASED[u]
    table = _SPEED if kind == "speed" else _TORQUE
    value = table.get(u.lower())
    return None if value is None else scale * value


ROLES = ("engine_speed", "motor_speed", "motor_torque", "fuel_injection", "damper_torque_true")
REQUIRED, INPUTS = ROLES[:3], ROLES[:4]
KIND = {"engine_speed": "speed", "motor_speed": "speed", "motor_torque": "torque",
        "fuel_injection": None, "damper_torque_true": "torque"}
CONTRACT = {"engine_speed": ("EngineData", "EngineSpeed"), "motor_speed": ("IsgData", "IsgSpeed"),
            "motor_torque": ("IsgData", "IsgTorque"), "fuel_injection": ("EngineData", "FuelInjection"),
            "damper_torque_true": ("PlantTruth", "DamperTorqueTrue")}


@dataclasses.dataclass
class Role:
    name: str
    message: object        # cantools Message
    signal: object         # cantools Signal
    factor: float | None   # to rad/s or N·m; None: a flag (fuel injection)

    @property
    def ref(self) -> str:
        return f"{self.message.name}.{self.signal.name}"


def parse_pairs(items, option: str, what: str) -> dict:
    out = {}
    for item in items or ():
        role, sep, value = (x.strip() for x in item.partition("="))
        if not sep or not value:
            raise UsageError(f"{option} {item!r}: expected ROLE={what}")
        if role not in ROLES:
            raise UsageError(f"{option} {item!r}: unknown role {role!r} (roles: {', '.join(ROLES)})")
        out[role] = value
    return out


def _signal(db, role: str, ref: str):
    msg_name, _, sig_name = ref.rpartition(".")
    msg = next((m for m in db.messages if m.name == msg_name), None)
    sig = next((s for s in msg.signals if s.name == sig_name), None) if msg else None
    if sig is None:
        names = [f"{m.name}.{s.name}" for m in db.messages for s in m.signals]
        near = difflib.get_close_matches(ref, names, n=5, cutoff=0.6)
        near += [n for n in names if n.rpartition(".")[2].lower() == sig_name.lower() and n not in near]
        near += [n for n in names if n not in near and difflib.get_close_matches(
            sig_name.lower(), [n.rpartition(".")[2].lower()], cutoff=0.75)][:5]
        raise UsageError(f"--map {role}={ref}: the DBC has no signal {ref!r} (MESSAGE.SIGNAL)"
                         + (f"; near matches: {', '.join(near[:8])}" if near else ""))
    return msg, sig


def resolve_roles(db, maps: dict, units: dict):
    """-> (contract: bool, {role: Role}); UsageError for anything missing or unknown."""
    has = lambda r: any(m.name == CONTRACT[r][0] and CONTRACT[r][1] in [s.name for s in m.signals]
                        for m in db.messages)
    ours = all(has(r) for r in INPUTS)
    wanted = {r: ".".join(CONTRACT[r]) for r in ROLES if ours and has(r)}
    wanted.update(maps)
    missing = [r for r in REQUIRED if r not in wanted]
    if missing:
        raise UsageError(f"no signal for the required role(s) {', '.join(missing)}: the DBC is not the "
                         f"contract DBC, map them with --map ROLE=MESSAGE.SIGNAL (required: "
                         f"{', '.join(REQUIRED)}; optional: fuel_injection, damper_torque_true)")
    contract = ours and all(wanted[r] == ".".join(CONTRACT[r]) and r not in units for r in INPUTS)
    signals, roles = {role: _signal(db, role, ref) for role, ref in wanted.items()}, {}
    for role, (msg, sig) in signals.items():
        ref, f = wanted[role], None
        if KIND[role]:
            unit = units.get(role, sig.unit)
            f = factor(KIND[role], unit)
            if f is None:
                where = f"--unit {role}={unit}" if role in units else f"{ref} ({role})"
                raise UsageError(f"{where}: {'unknown' if unit else 'missing'} {KIND[role]} unit"
                                 f"{f' {unit!r}' if unit else ''}; known: {KNOWN[KIND[role]]}; "
                                 f"override with --unit {role}=UNIT")
        roles[role] = Role(role, msg, sig, f)
    return contract, roles


class Extract:
    """Vectorised decode of the messages that carry roles: per message, the accepted frames'
    timestamps and role values in rad/s, N·m or 0/1 (NaN where a multiplexer leaves it out)."""

    def __init__(self, db, roles: dict, strict: bool = False):
        from .bulkdecode import MessageDecoder
        self.strict = strict                     # IDs as InputDecoder: 8-digit candump IDs are extended
        self.msgs = {}
        for r in roles.values():
            self.msgs.setdefault(r.message.name, (r.message, MessageDecoder(r.message), []))[2].append(r)
        self.known = np.array([m.frame_id | (int(bool(m.is_extended_frame)) << 32) for m in db.messages])
        self.parts = {name: [] for name in self.msgs}
        self.seen, self.good, self.stats = Counter(), Counter(), Counter()   # frames per message

    def feed(self, chunk) -> None:
        from .base import KIND_DATA
        ids, ext, data = chunk.arbitration_id.astype(np.int64), chunk.is_extended, chunk.kind == KIND_DATA
        self.stats["no_timestamp"] += int((data & ~np.isfinite(chunk.timestamp)).sum())
        data &= np.isfinite(chunk.timestamp)
        key = ids | (ext.astype(np.int64) << 32)
        known = np.isin(key, self.known) | (ext & (ids < 0x800) & np.isin(ids, self.known))
        self.stats["unknown_id"] += int((data & ~known).sum())
        used = np.zeros(len(chunk), bool)
        for name, (msg, dec, roles) in self.msgs.items():
            std = not msg.is_extended_frame      # else candump's 8-digit 11-bit IDs match, as in tools.decode
            lenient = std & (ids < 0x800) & (not self.strict)
            rows = np.flatnonzero(data & (ids == msg.frame_id) & ((ext != std) | lenient))
            used[rows], self.seen[name] = True, self.seen[name] + rows.size
            if not rows.size:
                continue
            res = dec.decode(chunk.data[rows], dlc=chunk.dlc[rows])
            ok, bad, values = res.valid, np.zeros(rows.size, bool), {}
            self.stats["dlc"] += int(res.short.sum())
            self.stats["decode"] += int((~res.valid & ~res.short).sum())
            for r in roles:
                v = np.asarray(res[r.signal.name], dtype=float)
                present = res.present.get(r.signal.name, np.ones(rows.size, bool))
                lo, hi = r.signal.minimum, r.signal.maximum
                with np.errstate(invalid="ignore"):
                    bad |= present & ~(np.isfinite(v) & (lo is None or v >= lo) & (hi is None or v <= hi))
                values[r.name] = np.where(present, (v != 0) * 1.0 if r.factor is None else v * r.factor, np.nan)
            self.stats["range"] += int((ok & bad).sum())
            ok = ok & ~bad
            self.stats["decoded"] += int(ok.sum())
            self.good[name] += int(ok.sum())
            self.parts[name].append((chunk.timestamp[rows][ok], {k: v[ok] for k, v in values.items()}))
        self.stats["ignored"] += int((data & known & ~used).sum())

    def take(self, name: str):
        """(timestamps sorted, {role: values}) of one message; forgets what it collected."""
        parts, self.parts[name] = self.parts[name], []
        cat = lambda xs: np.concatenate(xs) if xs else np.empty(0)
        ts = cat([p[0] for p in parts])
        order = np.argsort(ts, kind="stable")
        return ts[order], {r.name: cat([p[1][r.name] for p in parts])[order] for r in self.msgs[name][2]}
