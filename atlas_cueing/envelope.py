"""The machine envelope: what the Atlas machine can physically do, fixed at install.

A :class:`PlatformConfig` says how to drive the machine; the envelope says how far any
config may ask it to go. It is read from its own YAML file (``--envelope FILE`` on ``run``
and ``serve``, else ``$ATLAS_CUEING_ENVELOPE``, else ``<state>/envelope.yaml`` if present,
else the embedded default ``atlas_cueing/data/envelope.yaml``), is never writable through
the API, and every config from a file or the API is checked against it
(:func:`envelope_problems`): a config that asks for more is refused, naming the field and
the bound.

Besides the physical limits the envelope holds the install's policy for the config's paths
and the API host (:func:`confinement_problems`): ``api.token_file`` and
``source.replay_file`` must resolve (symlinks and ``..`` followed) inside the state
directory, the directory of the config file, the user data directory
(``$XDG_DATA_HOME/atlas-cueing``), the package's data, the repository's ``configs/`` or one
of the envelope's ``data_dirs``; an ``api.host`` other than loopback
needs ``allow_remote_api: true`` in the envelope file (or ``--allow-remote-api`` on the
command line), which the API cannot set.
"""

from __future__ import annotations

import ipaddress
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from .config import ConfigError, PlatformConfig, parse_model

ENVELOPE_ENV = "ATLAS_CUEING_ENVELOPE"
DEFAULT_ENVELOPE_PATH = Path(__file__).with_name("data") / "envelope.yaml"
#: Data directories every install has: the package's own data and, in a checkout, ``configs/``.
BUILTIN_DATA_DIRS = (Path(__file__).with_name("data"), Path(__file__).resolve().parents[1] / "configs")
#: Never a root for config paths (a token or a replay file there would read system files).
SYSTEM_DIRS = ("/", "/etc", "/usr", "/bin", "/sbin", "/lib", "/lib64", "/boot", "/dev", "/proc", "/sys", "/root",
               "/var", "/run", "/home")
#: Paths in a config never resolve into these, whatever the roots.
FORBIDDEN_TREES = ("/proc", "/sys", "/dev", "/etc/shadow", "/etc/passwd", "/etc/gshadow", "/etc/sudoers")

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
PosVec3 = Annotated[list[Pos], Field(min_length=3, max_length=3)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Range(_Model):
    """Closed interval ``[min, max]`` a config value must lie in."""

    min: float
    max: float

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.min > self.max:
            raise ValueError(f"min {self.min} is above max {self.max}")
        return self


class AxisBound(_Model):
    """A per-axis gantry limit: the config's value on each axis x, y, z must lie in
    ``[min, max[i]]`` (the machine cannot do more than ``max``; a limit below ``min`` is
    a typo, not a machine)."""

    min: Pos
    max: PosVec3

    @model_validator(mode="after")
    def _ordered(self) -> AxisBound:
        if self.min > min(self.max):
            raise ValueError(f"min {self.min} is above max {self.max}")
        return self


class ScalarBound(_Model):
    min: Pos
    max: Pos

    @model_validator(mode="after")
    def _ordered(self) -> ScalarBound:
        if self.min > self.max:
            raise ValueError(f"min {self.min} is above max {self.max}")
        return self


class GantryEnvelope(_Model):
    """Stroke (half-travel about home), velocity, acceleration and jerk per axis x, y, z."""

    position_m: AxisBound
    velocity_m_s: AxisBound
    acceleration_m_s2: AxisBound
    jerk_m_s3: AxisBound


class SphereEnvelope(_Model):
    """|Omega|, |dOmega/dt|, |d2Omega/dt2| of the sphere in W."""

    rate_rad_s: ScalarBound
    accel_rad_s2: ScalarBound
    jerk_rad_s3: ScalarBound


class WheelEnvelope(_Model):
    speed_rad_s: ScalarBound
    accel_rad_s2: ScalarBound


class GeometryEnvelope(_Model):
    """Radii a geometry may have (every wheel; the sphere through the contact points)."""

    wheel_radius_m: ScalarBound
    sphere_radius_m: ScalarBound


class MachineEnvelope(_Model):
    """What the machine can physically do, and the install's policy for paths and host.

    ``ranges`` maps a dotted config field (``cueing.tilt.lp_zeta``; a vector field bounds
    each of its elements) to the interval its value must lie in. Keys must name numeric
    fields of :class:`PlatformConfig`.
    """

    #: The API may listen on a host other than loopback (an install decision; the API cannot set it).
    allow_remote_api: bool = False
    #: Zenoh may listen on, and the FlightGear bridge receive on, an address other than
    #: loopback (a deployment across hosts: an install decision; the API cannot set it).
    allow_remote_network: bool = False
    #: Extra absolute directories where ``api.token_file`` and ``source.replay_file`` may live.
    data_dirs: list[str] = Field(default_factory=list)
    gantry: GantryEnvelope
    sphere: SphereEnvelope
    wheel: WheelEnvelope
    geometry: GeometryEnvelope
    ranges: dict[str, Range]

    #: Directories the config's paths are confined to; None: not checked (not bound to an install).
    _roots: tuple[Path, ...] | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _known_fields(self) -> MachineEnvelope:
        numeric = set(numeric_fields())
        for key in self.ranges:
            if key not in numeric:
                raise ValueError(f"ranges: {key!r} is not a numeric field of the platform config")
        for d in self.data_dirs:
            if not Path(d).is_absolute():
                raise ValueError(f"data_dirs: {d!r} is not an absolute path")
            if _is_system_dir(Path(d)):
                raise ValueError(f"data_dirs: {d!r} is a system directory; name a directory of the install")
        return self

    def confined(self, *dirs: str | Path | None, allow_remote_api: bool = False) -> MachineEnvelope:
        """This envelope bound to an install: paths confined to ``dirs`` (the state
        directory, the config file's directory), the envelope's ``data_dirs`` and the
        built-in data directories; ``allow_remote_api`` as given on the command line."""
        env = self.model_copy(update={"allow_remote_api": True}) if allow_remote_api else self.model_copy()
        roots = [Path(d) for d in dirs if d is not None] + [Path(d) for d in self.data_dirs]
        roots += [d for d in BUILTIN_DATA_DIRS if d.is_dir()] + [user_data_dir()]
        env._roots = tuple(_resolve(r) for r in roots if not _is_system_dir(_resolve(r)))
        return env

    @property
    def roots(self) -> tuple[Path, ...] | None:
        """The directories paths are confined to; None for an envelope not bound to an install."""
        return self._roots


def user_data_dir() -> Path:
    """``$XDG_DATA_HOME/atlas-cueing`` (default ``~/.local/share/atlas-cueing``): where an
    operator keeps vehicle recordings to replay and token files."""
    return Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share") / "atlas-cueing"


# -- which config fields are numbers -----------------------------------------------------------


def _model_of(annotation: Any) -> type[BaseModel] | None:
    for t in (annotation, *getattr(annotation, "__args__", ())):
        if isinstance(t, type) and issubclass(t, BaseModel):
            return t
    return None


def _numeric_leaves(model: type[BaseModel], prefix: str) -> Iterator[str]:
    for name, f in model.model_fields.items():
        sub = _model_of(f.annotation)
        path = f"{prefix}{name}"
        if sub is not None:
            yield from _numeric_leaves(sub, path + ".")
            continue
        text = str(f.annotation)
        if f.annotation in (int, float) or ("float" in text and text.startswith("list")):
            yield path


def numeric_fields() -> list[str]:
    """Dotted names of every numeric field of the config (scalars and vectors), not
    inside lists of models (geometry wheels, checked by :class:`GeometryEnvelope`)."""
    return list(_numeric_leaves(PlatformConfig, ""))


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if cfg is None:
            return None
        cfg = getattr(cfg, part)
    return cfg


# -- the checks ----------------------------------------------------------------------------------


_UNITS = (("_m_s3", "m/s^3"), ("_m_s2", "m/s^2"), ("_m_s", "m/s"), ("_rad_s3", "rad/s^3"), ("_rad_s2", "rad/s^2"),
          ("_rad_s", "rad/s"), ("_deg_s", "deg/s"), ("_deg", "deg"), ("_1_s", "1/s"), ("_ms", "ms"), ("_hz", "Hz"),
          ("_s", "s"), ("_m", "m"))


def _unit(field: str) -> str:
    name = field.rsplit(".", 1)[-1].split("[", 1)[0]
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return " " + unit
    return ""


def _check(field: str, value: float, lo: float, hi: float, unit: str | None = None) -> Iterator[tuple[str, str]]:
    u = _unit(field) if unit is None else unit
    if not math.isfinite(value):
        yield field, f"{value} is not a finite number"
    elif value > hi:
        yield field, f"{value:.6g} exceeds the machine envelope {hi:.6g}{u}"
    elif value < lo:
        yield field, f"{value:.6g} is below the machine envelope minimum {lo:.6g}{u}"


def _each(field: str, value: Any) -> Iterator[tuple[str, float]]:
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            yield f"{field}[{i}]", float(v)
    elif value is not None:
        yield field, float(value)


def envelope_problems(cfg: PlatformConfig, env: MachineEnvelope) -> list[tuple[str, str]]:
    """Where ``cfg`` asks for more than the machine can do: (dotted field, reason) pairs,
    e.g. ``("gantry.limits.position_m[0]", "1e+09 exceeds the machine envelope 1.2 m")``."""
    out: list[tuple[str, str]] = []
    lim = cfg.gantry.limits
    for name in ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3"):
        b: AxisBound = getattr(env.gantry, name)
        for i, v in enumerate(getattr(lim, name)):
            out += _check(f"gantry.limits.{name}[{i}]", float(v), b.min, b.max[i])
    d = cfg.drives
    for field, bound in (("max_wheel_speed_rad_s", env.wheel.speed_rad_s),
                         ("max_wheel_accel_rad_s2", env.wheel.accel_rad_s2),
                         ("max_sphere_rate_rad_s", env.sphere.rate_rad_s),
                         ("max_sphere_accel_rad_s2", env.sphere.accel_rad_s2),
                         ("max_sphere_jerk_rad_s3", env.sphere.jerk_rad_s3)):
        out += _check(f"drives.{field}", float(getattr(d, field)), bound.min, bound.max)
    out += _geometry_problems(cfg, env.geometry)
    for key, r in env.ranges.items():
        for field, v in _each(key, _get(cfg, key)):
            out += _check(field, v, r.min, r.max)
    return out


def _geometry_problems(cfg: PlatformConfig, g: GeometryEnvelope) -> Iterator[tuple[str, str]]:
    wr, sr = g.wheel_radius_m, g.sphere_radius_m
    ring = cfg.geometry.ring
    if ring is not None:
        yield from _check("geometry.ring.rz", ring.rz, wr.min, wr.max, " m")
        yield from _check("geometry.ring (sphere radius, hypot(r1x, r1z))", math.hypot(ring.r1x, ring.r1z),
                          sr.min, sr.max, " m")
    for k, w in enumerate(cfg.geometry.wheels or []):
        yield from _check(f"geometry.wheels[{k}].radius", w.radius, wr.min, wr.max, " m")
        yield from _check(f"geometry.wheels[{k}].contact (sphere radius)", math.sqrt(sum(x * x for x in w.contact)),
                          sr.min, sr.max, " m")


_LOOPBACK_NAMES = ("localhost", "localhost.localdomain", "ip6-localhost", "ip6-loopback")


def is_loopback_host(host: str) -> bool:
    """127.0.0.0/8, ::1 or a loopback name; never a wildcard (0.0.0.0, ::) or a remote host."""
    h = host.strip().strip("[]").lower()
    if h in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _resolve(p: Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.path.expanduser(str(p)))))


def _is_system_dir(p: Path) -> bool:
    return str(_resolve(p)) in {str(_resolve(Path(s))) for s in SYSTEM_DIRS}


def _inside(p: Path, root: Path) -> bool:
    return p == root or root in p.parents


def path_problem(field: str, value: str, roots: Iterable[Path]) -> str | None:
    """Why ``value`` may not be used for ``field`` (None: it may)."""
    roots = list(roots)
    if "\x00" in value:
        return "a path cannot hold a NUL character"
    p = _resolve(Path(value))
    if any(_inside(p, _resolve(Path(t))) for t in FORBIDDEN_TREES):
        return f"{value!r} resolves to {p}, a system file no config may name"
    if not any(_inside(p, r) for r in roots):
        where = ", ".join(str(r) for r in roots) or "(none)"
        return f"{value!r} resolves to {p}, outside the state and data directories ({where})"
    return None


def _endpoint_host(endpoint: str | None) -> str | None:
    """The host of ``tcp/127.0.0.1:7447``, ``tls/[::1]:7447`` or ``127.0.0.1:5500``."""
    if not endpoint:
        return None
    addr = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    addr = addr.split("#", 1)[0]
    if addr.startswith("["):
        return addr[1:addr.find("]")] if "]" in addr else addr
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def confinement_problems(cfg: PlatformConfig, env: MachineEnvelope) -> list[tuple[str, str]]:
    """Paths outside the install's directories and a non-loopback API host without the
    opt-in; empty for an envelope not bound to an install (:meth:`MachineEnvelope.confined`)."""
    if env.roots is None:
        return []
    out: list[tuple[str, str]] = []
    if not env.allow_remote_api and not is_loopback_host(cfg.api.host):
        out.append(("api.host", f"{cfg.api.host!r} is not loopback (127.0.0.0/8, ::1, localhost); a remote API "
                                "needs allow_remote_api: true in the envelope file or --allow-remote-api"))
    if not env.allow_remote_network:
        listens = [("zenoh.listen", e) for e in cfg.zenoh.listen] + [("source.udp_listen", cfg.source.udp_listen)]
        for field, endpoint in listens:
            host = _endpoint_host(endpoint)
            if host is not None and not is_loopback_host(host):
                out.append((field, f"{endpoint!r} listens beyond loopback; a deployment across hosts needs "
                                   "allow_remote_network: true in the envelope file"))
    tls = cfg.zenoh.tls
    paths = [("api.token_file", cfg.api.token_file), ("source.replay_file", cfg.source.replay_file)]
    if tls is not None:
        paths += [(f"zenoh.tls.{k}", getattr(tls, k)) for k in ("root_ca_certificate", "certificate", "private_key")]
    for field, value in paths:
        if value is not None:
            why = path_problem(field, value, env.roots)
            if why:
                out.append((field, why))
    return out


# -- loading -------------------------------------------------------------------------------------


def parse_envelope(data: Any, source: str = "envelope") -> MachineEnvelope:
    return parse_model(MachineEnvelope, data, source, "machine envelope")


def load_envelope(path: str | Path) -> MachineEnvelope:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the machine envelope: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML: {err}") from None
    return parse_envelope(data, str(p))


_DEFAULT: MachineEnvelope | None = None
_CURRENT: MachineEnvelope | None = None


def default_envelope() -> MachineEnvelope:
    """The embedded default envelope (``atlas_cueing/data/envelope.yaml``), read once."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_envelope(DEFAULT_ENVELOPE_PATH)
    return _DEFAULT


def set_process_envelope(env: MachineEnvelope | None) -> None:
    """Make ``env`` what ``envelope=None`` means in this process (a stage started with
    ``--envelope``); None: back to the embedded default."""
    global _CURRENT
    _CURRENT = env


def process_envelope() -> MachineEnvelope:
    """The envelope of this process: the one set by :func:`set_process_envelope`, else the embedded default."""
    return _CURRENT if _CURRENT is not None else default_envelope()


def envelope_path(explicit: str | Path | None, state_dir: str | Path | None) -> Path:
    """Where the envelope comes from: ``explicit``, else ``$ATLAS_CUEING_ENVELOPE``, else
    ``<state>/envelope.yaml`` if present, else the embedded default."""
    if explicit:
        return Path(explicit)
    env = os.environ.get(ENVELOPE_ENV, "").strip()
    if env:
        return Path(env)
    if state_dir is not None and (Path(state_dir) / "envelope.yaml").is_file():
        return Path(state_dir) / "envelope.yaml"
    return DEFAULT_ENVELOPE_PATH


def resolve_envelope(explicit: str | Path | None, state_dir: str | Path | None) -> MachineEnvelope:
    p = envelope_path(explicit, state_dir)
    return default_envelope() if p == DEFAULT_ENVELOPE_PATH else load_envelope(p)


def check_config(cfg: PlatformConfig, env: MachineEnvelope, source: str = "config") -> PlatformConfig:
    """``cfg`` if it lies in the envelope (and its paths and host are confined), else
    :class:`ConfigError` naming every field and bound (the CLI exits 2)."""
    problems = envelope_problems(cfg, env) + confinement_problems(cfg, env)
    if problems:
        raise ConfigError(f"{source}: refused by the machine envelope\n"
                          + "\n".join(f"{f}: {r}" for f, r in problems))
    return cfg
