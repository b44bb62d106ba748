"""A plant from a URDF file, read as published: a tree of links reduced to a fixed-base chain.

:func:`read_model` parses the file (``xml.etree.ElementTree``) into a :class:`Model`: every
link's inertial, every joint's origin, axis, limits, damping and ``mimic``, checked (finite
numbers within :data:`MAX_NUMBER`, unit-able axes, unique names, one root, no closed chain) and
the elements the model does not use listed (:attr:`Model.unused`). :func:`reduce` turns a model
and the :class:`Options` of a config (``plant.joints``, ``plant.lock``, ``plant.gravity``,
``plant.tool``, ``plant.payload``) into the :class:`~dobjax.plants.rigid_body.Chain` of the kept
joints:

- the kept joints (by default every movable joint, which must then lie on one path from the
  root) move; every other movable joint is locked at its ``plant.lock`` position (default 0,
  clipped into its limits), and a ``mimic`` joint follows its master's position;
- every link is merged into the body of the last kept joint above it (its inertial rotated and
  moved by the parallel-axis theorem), whatever side of the chain it hangs on; what hangs on the
  root before the first kept joint is the fixed base. The inertias of the links that move are
  checked (positive definite; one that breaks the triangle inequality is noted, not refused);
  those of the fixed base never enter the model and are not.

:class:`UrdfPlant` makes that chain the commands' plant (scalar parameters, the default scenario
and distribution, the effort limits as the actuator's), and :func:`plant_spec` its
:class:`~tuning.plantspec.PlantSpec`, built once per file version and options. What it refuses
is a :class:`UrdfError`, one line naming the problem. The conventions: docs/urdf.md; a guide:
docs/robots.md.
"""

from __future__ import annotations

import hashlib
import math
import sys
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax.plants import rigid_body
from dobjax.plants.base import Plant, make_plant
from dobjax.scenario import Disturbance, Reference, Scenario
from tuning.errors import UserError

__all__ = [
    "PLANT_KEYS",
    "Model",
    "Options",
    "UrdfError",
    "UrdfPlant",
    "from_urdf",
    "plant_spec",
    "read_chain",
    "read_model",
    "reduce",
    "resolve",
]

_MOVABLE = {"revolute": rigid_body.REVOLUTE, "continuous": rigid_body.REVOLUTE}
_MOVABLE["prismatic"] = rigid_body.PRISMATIC
_REFUSED = ("floating", "planar")
#: The largest magnitude of any number in a file: beyond it the dynamics lose all precision or
#: overflow float64 (a mass of 1e9 kg at 1e9 m is 1e27 kg m, still exact to 16 digits).
MAX_NUMBER = 1e9
#: The largest URDF file read [bytes].
MAX_BYTES = 64 * 2**20
#: The relative slack of the triangle inequality ``I1 + I2 >= I3`` of the principal moments
#: (a thin rod's, written to a few digits, meets it to rounding only).
TRIANGLE_RTOL = 1e-6
_SIX = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


class UrdfError(UserError, ValueError):
    """A URDF file (or a ``plant`` option) this toolkit cannot use; one line says why."""


# ------------------------------------------------------------------ reading the file


def _floats(text: str | None, count: int, default: Sequence[float], where: str) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=float)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise UrdfError(f"{where}: not {count} numbers: {_cut(text)!r}") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{where}: not {count} finite numbers: {_cut(text)!r}")
    if any(abs(v) > MAX_NUMBER for v in values):
        raise UrdfError(f"{where}: {_cut(text)!r} is beyond {MAX_NUMBER:g} in magnitude")
    return np.asarray(values)


def _cut(text: str, limit: int = 40) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _number(element: ET.Element, key: str, where: str, default: float | None = None) -> float:
    text = element.get(key)
    if text is None:
        if default is None:
            raise UrdfError(f"{where}: missing attribute {key!r}")
        return default
    return float(_floats(text, 1, (), f"{where} {key}")[0])


def _rpy(rpy: np.ndarray) -> np.ndarray:
    """URDF's fixed-axis roll-pitch-yaw: ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    (sr, cr), (sp, cp), (sy, cy) = ((math.sin(a), math.cos(a)) for a in rpy)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _origin(element: ET.Element, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(R, p)`` of an element's ``<origin>`` (identity if absent)."""
    origin = element.find("origin")
    if origin is None:
        return np.eye(3), np.zeros(3)
    p = _floats(origin.get("xyz"), 3, (0, 0, 0), f"{where} origin xyz")
    rpy = _floats(origin.get("rpy"), 3, (0, 0, 0), f"{where} origin rpy")
    return _rpy(rpy), p


class Inertial(NamedTuple):
    """A link's mass [kg], centre of mass [m] and rotational inertia about it [kg m^2], in the
    frame of the link (or, merged, of the body it belongs to)."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


def _check_inertia(inertia: np.ndarray, where: str) -> bool:
    """A moving link's inertia (URDF writes six numbers, so it is symmetric) must be positive
    (semi)definite: :class:`UrdfError` otherwise. True where its principal moments break the
    triangle inequality (``I1 + I2 >= I3``: no real body has them, yet published files do, and
    the mass matrix stays positive definite; the caller notes it), False otherwise.
    The limiting cases of real bodies pass: an inertia of zeros (a point mass, a massless frame)
    and a thin rod's zero moment about its axis (the textbook two-link arm's,
    robots/two_link.urdf), to rounding (:data:`TRIANGLE_RTOL` of the largest)."""
    if not np.any(inertia):
        return False
    moments = np.linalg.eigvalsh(inertia)
    if not np.all(np.isfinite(moments)) or moments[0] < -TRIANGLE_RTOL * abs(moments[2]):
        raise UrdfError(f"{where}: not positive definite (principal moments {_show(moments)})")
    return bool(moments[0] + moments[1] < moments[2] * (1 - TRIANGLE_RTOL))


def _show(values) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in values) + "]"


def _inertial(link: ET.Element, path: Path) -> Inertial | None:
    """The link's :class:`Inertial` in its own frame, or None without an ``<inertial>``."""
    where = f"{path}: link {link.get('name')!r} inertial"
    inertial = link.find("inertial")
    if inertial is None:
        return None
    rot, com = _origin(inertial, where)
    mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
    if mass_el is None:
        raise UrdfError(f"{where}: no <mass>")
    mass = _number(mass_el, "value", f"{where} mass")
    if mass < 0:
        raise UrdfError(f"{where}: negative mass {mass}")
    if inertia_el is None:
        raise UrdfError(f"{where}: no <inertia>")
    ixx, ixy, ixz, iyy, iyz, izz = (_number(inertia_el, k, f"{where} inertia", 0.0) for k in _SIX)
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    # checked in reduce, for the links that move (those of the fixed base never enter the model)
    return Inertial(mass, com, rot @ inertia @ rot.T)


def _merge(bodies):
    """One ``(mass, com, inertia)`` from several in the same frame (parallel-axis theorem)."""
    mass = sum(m for m, _, _ in bodies)
    if mass <= 0:
        return Inertial(0.0, np.zeros(3), sum((i for _, _, i in bodies), np.zeros((3, 3))))
    com = sum(m * c for m, c, _ in bodies) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in bodies:
        r = c - com
        inertia = inertia + i + m * (r @ r * np.eye(3) - np.outer(r, r))
    return Inertial(mass, com, inertia)


class Joint(NamedTuple):
    """A joint as read: its kind (a URDF type), links, origin, unit axis and limits."""

    name: str
    kind: str  # revolute, continuous, prismatic or fixed
    parent: str
    child: str
    rotation: np.ndarray  # (3, 3) the joint frame in the parent link's frame
    translation: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit
    lower: float  # -inf where none
    upper: float  # +inf where none
    effort: float  # [N m or N], 0 where none
    velocity: float  # [rad/s or m/s], +inf where none
    damping: float
    mimic: tuple[str, float, float] | None  # (master, multiplier, offset)

    @property
    def movable(self) -> bool:
        return self.kind in _MOVABLE


class Model(NamedTuple):
    """A URDF file as read: its links (inertials by name, None without one), its joints by
    name in file order, the root link, the tree (each link's child joints), the elements the
    model does not use (each with its count), and the file's SHA-256."""

    name: str
    path: Path
    inertials: dict[str, Inertial | None]
    joints: dict[str, Joint]
    root: str
    children: dict[str, list[str]]  # link -> the names of its child joints
    unused: dict[str, int]
    sha256: str

    def path_to(self, link: str) -> list[str]:
        """The joints from the root down to ``link``."""
        parent_joint = {j.child: j.name for j in self.joints.values()}
        out = []
        while link in parent_joint:
            name = parent_joint[link]
            out.append(name)
            link = self.joints[name].parent
        return out[::-1]


def _parse(path: Path) -> tuple[ET.Element, bytes]:
    try:
        if not path.is_file():
            raise UrdfError(f"no URDF file at {str(path)!r}")
        if path.stat().st_size > MAX_BYTES:
            raise UrdfError(f"{path}: larger than {MAX_BYTES // 2**20} MiB")
        data = path.read_bytes()
    except OSError as exc:
        raise UrdfError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise UrdfError(f"{path}: malformed XML ({exc})") from None
    if root.tag != "robot":
        raise UrdfError(f"{path}: the root element is <{root.tag}>, not <robot>")
    return root, data


def _bound(limit: ET.Element, key: str, where: str) -> float | None:
    """A joint's ``lower`` or ``upper`` limit (0 where not given); None for one beyond
    :data:`MAX_NUMBER` in magnitude, which reads as no limit (Gazebo's conversions write
    -1e16 and 1e16 for a joint without one)."""
    text = limit.get(key)
    try:
        value = float(text) if text is not None else 0.0
    except ValueError:
        value = math.nan  # _number names the problem
    if math.isfinite(value) and abs(value) > MAX_NUMBER:
        return None
    return _number(limit, key, where, 0.0)


def _joint(el: ET.Element, path: Path, links, note) -> Joint:
    name, kind = el.get("name"), el.get("type")
    where = f"{path}: joint {name!r}"
    if kind in _REFUSED:
        raise UrdfError(f"{where} is {kind}; only fixed-base robots are read")
    if kind not in (*_MOVABLE, "fixed"):
        raise UrdfError(f"{where} has the unknown type {kind!r}")
    parent, child = el.find("parent"), el.find("child")
    if parent is None or child is None:
        raise UrdfError(f"{where} needs a <parent> and a <child>")
    p, c = parent.get("link"), child.get("link")
    for role, link in (("parent", p), ("child", c)):
        if link not in links:
            raise UrdfError(f"{where} names the unknown {role} link {link!r}")
    if p == c:
        raise UrdfError(f"{where} joins link {p!r} to itself (a closed chain)")
    rot, trans = _origin(el, where)
    axis_el = el.find("axis")
    axis = _floats(None if axis_el is None else axis_el.get("xyz"), 3, (1, 0, 0), f"{where} axis")
    norm2 = float(axis @ axis)
    if kind != "fixed":
        if norm2 == 0.0:
            raise UrdfError(f"{where} axis xyz has zero length")
        if not math.isfinite(norm2):
            raise UrdfError(f"{where} axis xyz has a length that overflows")
    axis = axis / math.sqrt(norm2) if norm2 > 0 and math.isfinite(norm2) else np.array([1.0, 0, 0])
    lower, upper, effort, velocity = -math.inf, math.inf, 0.0, math.inf
    limit = el.find("limit")
    if limit is not None and kind != "fixed":
        effort = _number(limit, "effort", f"{where} limit", 0.0)
        velocity = _number(limit, "velocity", f"{where} limit", 0.0)
        if effort < 0 or velocity < 0:
            raise UrdfError(f"{where} limit: negative effort or velocity")
        velocity = math.inf if velocity == 0 else velocity
        if kind != "continuous":
            lower = _bound(limit, "lower", f"{where} limit")
            upper = _bound(limit, "upper", f"{where} limit")
            if lower is None or upper is None:
                note(f"position limits beyond {MAX_NUMBER:g} (read as none)")
                lower = -math.inf if lower is None else lower
                upper = math.inf if upper is None else upper
            if lower == upper == 0.0:  # URDF's default: no range given
                lower, upper = -math.inf, math.inf
            elif lower > upper:
                raise UrdfError(f"{where} has lower limit {lower} > upper limit {upper}")
    dyn = el.find("dynamics")
    damping = 0.0 if dyn is None else _number(dyn, "damping", f"{where} dynamics", 0.0)
    if damping < 0:
        raise UrdfError(f"{where} has negative damping {damping}")
    mimic = None
    mim = el.find("mimic")
    if mim is not None and kind != "fixed":
        master = mim.get("joint")
        if not master:
            raise UrdfError(f"{where} mimic names no joint")
        mimic = (
            master,
            _number(mim, "multiplier", f"{where} mimic", 1.0),
            _number(mim, "offset", f"{where} mimic", 0.0),
        )
    return Joint(name, kind, p, c, rot, trans, axis, lower, upper, effort, velocity, damping, mimic)


def read_model(path) -> Model:
    """The :class:`Model` of a URDF file (module docstring); :class:`UrdfError` for one it cannot
    read."""
    path = Path(path)
    root_el, data = _parse(path)
    inertials: dict[str, Inertial | None] = {}
    for link in root_el.findall("link"):
        name = link.get("name")
        if not name:
            raise UrdfError(f"{path}: a <link> without a name")
        if name in inertials:
            raise UrdfError(f"{path}: link {name!r} is defined twice")
        inertials[name] = _inertial(link, path)
    if not inertials:
        raise UrdfError(f"{path}: no <link>")
    joints: dict[str, Joint] = {}
    children: dict[str, list[str]] = {}
    parent_of: dict[str, str] = {}
    unused: dict[str, int] = {}

    def note(what: str) -> None:
        unused[what] = unused.get(what, 0) + 1

    for el in root_el.findall("joint"):
        name = el.get("name")
        if not name:
            raise UrdfError(f"{path}: a <joint> without a name")
        if name in joints:
            raise UrdfError(f"{path}: joint {name!r} is defined twice")
        j = _joint(el, path, inertials, note)
        if j.child in parent_of:
            raise UrdfError(f"{path}: link {j.child!r} has two parent joints (a closed chain)")
        parent_of[j.child] = name
        joints[name] = j
        children.setdefault(j.parent, []).append(name)
        for tag in ("safety_controller", "calibration"):
            if el.find(tag) is not None:
                note(f"<{tag}>")
        dyn = el.find("dynamics")
        if dyn is not None and _number(dyn, "friction", f"{path}: joint {name!r} dynamics", 0.0):
            note("Coulomb friction")
    for tag in ("transmission", "gazebo"):
        for _ in root_el.findall(tag):
            note(f"<{tag}>")
    roots = [name for name in inertials if name not in parent_of]
    if not roots:
        raise UrdfError(f"{path}: every link has a parent (a closed chain)")
    if len(roots) > 1:
        shown = roots[:4] + (["..."] if len(roots) > 4 else [])
        raise UrdfError(f"{path}: {len(roots)} root links {shown} (not one connected tree)")
    seen, stack = {roots[0]}, [roots[0]]
    while stack:
        for jn in children.get(stack.pop(), []):
            child = joints[jn].child
            if child not in seen:
                seen.add(child)
                stack.append(child)
    if len(seen) != len(inertials):
        loose = sorted(set(inertials) - seen)[:4]
        raise UrdfError(f"{path}: links {loose} are not reached from the root (a loop)")
    for j in joints.values():
        if j.mimic is not None and j.mimic[0] not in joints:
            raise UrdfError(f"{path}: joint {j.name!r} mimics the unknown joint {j.mimic[0]!r}")
        if j.mimic is not None and not joints[j.mimic[0]].movable:
            raise UrdfError(f"{path}: joint {j.name!r} mimics the fixed joint {j.mimic[0]!r}")
    for j in joints.values():  # a mimic cycle: following the masters comes back
        k, seen_m = j, {j.name}
        while k.mimic is not None:
            k = joints[k.mimic[0]]
            if k.name in seen_m:
                raise UrdfError(f"{path}: joint {j.name!r} is in a mimic cycle")
            seen_m.add(k.name)
    name = root_el.get("name") or path.stem
    return Model(
        name, path, inertials, joints, roots[0], children, unused, hashlib.sha256(data).hexdigest()
    )


# ------------------------------------------------------------------ options and reduction


class Payload(NamedTuple):
    """The payload: its mass range [kg] (``(low, high)``) and its centre of mass in the tool
    link's frame [m]."""

    mass: tuple[float, float]
    com: tuple[float, float, float]


class Options(NamedTuple):
    """What a config says of a URDF robot beside its file (docs/urdf.md, "In a config")."""

    joints: tuple[str, ...] | None = None  # the kept joints; None: every movable joint
    lock: tuple[tuple[str, float], ...] = ()  # (joint, position) of locked joints
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    tool: str | None = None  # the link carrying the payload; None: the default
    payload: Payload | None = None  # None: the default range
    sha256: str | None = None  # the file's hash as recorded (checked against the file)


#: The keys of ``"plant": {"urdf": ...}``: (key, default shown, type, description) for
#: docs/config.md (tuning.schema's table).
PLANT_KEYS = (
    ("urdf", "(required)", "path", "the URDF file, from the current folder"),
    ("sha256", "the file's", "64 hex digits",
     "the file's SHA-256 as recorded; a file that no longer matches it is refused"),
    ("joints", "every movable joint", "list of joint names",
     "the kept joints, root to tip; they must lie on one path from the root"),
    ("lock", "0 (clipped into the limits)", "object: joint -> position",
     "the positions [rad or m] of the movable joints that are not kept"),
    ("gravity", "[0, 0, -9.81]", "3 numbers", "gravity in the root link's frame [m/s^2]"),
    ("tool", "the flange (see docs/urdf.md)", "link name",
     "the link carrying the payload, on the last kept body"),
    ("payload", "[0, 1/4 of the moving mass]", 'range, or {"mass": range, "com": [x, y, z]}',
     "the payload's mass range [kg] (distribution.params.payload's default) and its centre of "
     "mass in the tool link's frame [m]"),
)  # fmt: skip
_KEYS = tuple(k for k, *_ in PLANT_KEYS)


def _key(k: str) -> str:
    return f"config key 'plant.{k}'"


def _finite(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise UrdfError(f"{what} must be a finite number, got {_json(v)}")
    if abs(v) > MAX_NUMBER:
        raise UrdfError(f"{what} is beyond {MAX_NUMBER:g} in magnitude, got {_json(v)}")
    return float(v)


def _json(v) -> str:
    import json

    try:
        text = json.dumps(v)
    except (TypeError, ValueError, RecursionError):
        text = repr(v)
    return _cut(text, 60)


def _urdf_path(ref) -> str:
    if not isinstance(ref, Mapping):
        raise UrdfError('config key \'plant\' must be a plant\'s name or {"urdf": "path"}')
    extra = sorted(str(k) for k in set(ref) - set(_KEYS))
    if extra:
        raise UrdfError(f"unknown config key 'plant.{extra[0]}'")
    path = ref.get("urdf")
    if not isinstance(path, str) or not path:
        raise UrdfError("config key 'plant.urdf' must be the path of a URDF file")
    return path


def options(ref: Mapping) -> Options:
    """The :class:`Options` of a ``plant`` object (its keys' types and ranges; what needs the
    file is :func:`reduce`'s). One-line :class:`UrdfError` naming the key."""
    _urdf_path(ref)
    joints = ref.get("joints")
    if joints is not None:
        if not isinstance(joints, Sequence) or isinstance(joints, str) or not joints:
            raise UrdfError(f"{_key('joints')} must be a non-empty list of joint names or null")
        if not all(isinstance(j, str) for j in joints):
            raise UrdfError(f"{_key('joints')} must list joint names (strings)")
        dup = sorted({j for j in joints if list(joints).count(j) > 1})
        if dup:
            raise UrdfError(f"{_key('joints')} names joint {dup[0]!r} twice")
        joints = tuple(joints)
    lock = ref.get("lock") or {}
    if not isinstance(lock, Mapping):
        raise UrdfError(f"{_key('lock')} must be an object of joint positions")
    lock = tuple((str(k), _finite(v, f"{_key('lock')}.{k}")) for k, v in lock.items())
    g = ref.get("gravity", [0.0, 0.0, -9.81])
    if not isinstance(g, Sequence) or isinstance(g, str) or len(g) != 3:
        raise UrdfError(f"{_key('gravity')} must be 3 numbers [m/s^2], got {_json(g)}")
    gravity = tuple(_finite(v, f"{_key('gravity')}[{i}]") for i, v in enumerate(g))
    tool = ref.get("tool")
    if tool is not None and (not isinstance(tool, str) or not tool):
        raise UrdfError(f"{_key('tool')} must be a link's name or null")
    payload = _payload(ref.get("payload"))
    sha = ref.get("sha256")
    if sha is not None and not (
        isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)
    ):
        raise UrdfError(f"{_key('sha256')} must be 64 lowercase hex digits or null")
    return Options(joints, lock, gravity, tool, payload, sha)


def _payload(v) -> Payload | None:
    if v is None:
        return None
    com = (0.0, 0.0, 0.0)
    mass = v
    if isinstance(v, Mapping):
        extra = sorted(set(v) - {"mass", "com"})
        if extra:
            raise UrdfError(f"unknown config key 'plant.payload.{extra[0]}'")
        if "mass" not in v:
            raise UrdfError(f"{_key('payload')} needs a 'mass' range [kg]")
        mass, c = v["mass"], v.get("com", [0.0, 0.0, 0.0])
        if not isinstance(c, Sequence) or isinstance(c, str) or len(c) != 3:
            raise UrdfError(f"config key 'plant.payload.com' must be 3 numbers [m], got {_json(c)}")
        com = tuple(_finite(x, f"config key 'plant.payload.com[{i}]'") for i, x in enumerate(c))
    what = "config key 'plant.payload.mass'" if isinstance(v, Mapping) else _key("payload")
    if isinstance(mass, Sequence) and not isinstance(mass, str) and len(mass) == 2:
        low, high = (_finite(x, what) for x in mass)
    elif isinstance(mass, int | float) and not isinstance(mass, bool):
        low = high = _finite(mass, what)
    else:
        raise UrdfError(f"{what} must be a mass [kg] or a range [low, high], got {_json(mass)}")
    if low < 0 or low > high:
        raise UrdfError(f"{what} must be a range 0 <= low <= high [kg], got [{low:g}, {high:g}]")
    return Payload((low, high), com)


def _chain_of(model: Model, kept: Sequence[str]) -> None:
    """``kept`` lie root to tip on one path (each below the one before)."""
    path = model.path_to(model.joints[kept[-1]].child)
    on = [j for j in path if j in kept]
    if on != list(kept):
        raise UrdfError(
            f"{model.path}: {_key('joints')} {list(kept)} are not in order on one path from the "
            f"root (the path to {kept[-1]!r} passes {on})"
        )


def _default_joints(model: Model) -> tuple[str, ...]:
    """Every movable joint, if they lie on one path from the root; else the branches named."""
    movable = [j for j in model.joints.values() if j.movable]
    if not movable:
        raise UrdfError(f"{model.path}: the robot has no movable joint")
    deepest = max(movable, key=lambda j: len(model.path_to(j.child)))
    path = model.path_to(deepest.child)
    off = [j.name for j in movable if j.name not in path]
    if off:
        # the link where the path to an off-path joint leaves the main path
        other = model.path_to(model.joints[off[0]].child)
        pairs = zip([*path, None], other, strict=False)
        split = next(i for i, (a, b) in enumerate(pairs) if a != b)
        link = model.joints[other[split]].parent
        mine = next((j for j in path[split:] if model.joints[j].movable), path[split])
        theirs = next(j for j in other[split:] if model.joints[j].movable)
        raise UrdfError(
            f"{model.path}: the tree has two actuated branches at link {link!r} (through "
            f"{mine!r} and {theirs!r}): name the kept joints with 'plant.joints'"
        )
    return tuple(j.name for j in movable if j.mimic is None and j.name in path)


def _motion(j: Joint, q: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R, p)`` of a joint's child link in the parent link's frame, at position ``q``."""
    if j.kind == "fixed" or q == 0.0:
        return j.rotation, j.translation
    if j.kind == "prismatic":
        return j.rotation, j.translation + j.rotation @ (j.axis * q)
    x, y, z = j.axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    turn = np.eye(3) + math.sin(q) * k + (1 - math.cos(q)) * (k @ k)
    return j.rotation @ turn, j.translation


class Reduced(NamedTuple):
    """What :func:`reduce` makes of a model: the chain, the resolved options (every default
    filled: the kept joints, each locked joint's position, the tool), the payload's point in
    the last body's frame (None: its centre of mass) and the notes to print."""

    chain: rigid_body.Chain
    options: Options
    tip: np.ndarray | None
    notes: tuple[str, ...]


def reduce(model: Model, opts: Options | None = None) -> Reduced:
    """The chain of ``model``'s kept joints under ``opts`` (module docstring; None: the
    defaults)."""
    opts = Options() if opts is None else opts
    path = model.path
    if opts.sha256 is not None and opts.sha256 != model.sha256:
        raise UrdfError(
            f"{_key('sha256')}: {path} has changed since it was recorded (its SHA-256 is now "
            f"{model.sha256[:12]}..., recorded {opts.sha256[:12]}...)"
        )
    joints = model.joints
    if opts.joints is None:
        kept = _default_joints(model)
    else:
        kept = opts.joints
        unknown = [j for j in kept if j not in joints]
        if unknown:
            raise UrdfError(f"{path}: {_key('joints')} names no joint {unknown[0]!r}")
        fixed = [j for j in kept if not joints[j].movable]
        if fixed:
            raise UrdfError(f"{path}: {_key('joints')} names the fixed joint {fixed[0]!r}")
        mimics = [j for j in kept if joints[j].mimic is not None]
        if mimics:
            j = joints[mimics[0]]
            raise UrdfError(
                f"{path}: {_key('joints')} names {j.name!r}, which mimics {j.mimic[0]!r} (keep "
                "its master; it follows)"
            )
        _chain_of(model, kept)
    kept_set = set(kept)
    # the locked joints' positions
    lock = dict(opts.lock)
    for name, q in lock.items():
        if name not in joints:
            raise UrdfError(f"{path}: {_key('lock')} names no joint {name!r}")
        j = joints[name]
        if not j.movable:
            raise UrdfError(f"{path}: {_key('lock')} names the fixed joint {name!r}")
        if name in kept_set:
            raise UrdfError(f"{path}: {_key('lock')} names {name!r}, a kept joint")
        if j.mimic is not None:
            raise UrdfError(f"{path}: {_key('lock')} names {name!r}, which follows {j.mimic[0]!r}")
        if not j.lower <= q <= j.upper:
            raise UrdfError(
                f"{path}: config key 'plant.lock.{name}' = {q:g} is outside its limits "
                f"[{j.lower:g}, {j.upper:g}]"
            )
    position: dict[str, float] = {}

    def at(name: str) -> float:
        j = joints[name]
        if j.mimic is not None:
            master, mult, offset = j.mimic
            if master in kept_set:
                raise UrdfError(
                    f"{path}: joint {name!r} mimics {master!r}, which is kept: a locked joint "
                    f"cannot follow a moving one (keep the arm's joints with 'plant.joints' and "
                    f"leave {master!r} out)"
                )
            return mult * at(master) + offset
        if name in lock:
            return lock[name]
        return min(max(0.0, j.lower), j.upper)

    for j in joints.values():
        if j.movable and j.name not in kept_set:
            position[j.name] = at(j.name)
    # walk the tree: each link's body (-1 the base) and its pose in that body's frame
    body_of: dict[str, int] = {model.root: -1}
    pose: dict[str, tuple[np.ndarray, np.ndarray]] = {model.root: (np.eye(3), np.zeros(3))}
    frames: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(kept)
    index = {name: i for i, name in enumerate(kept)}
    stack = [model.root]
    while stack:
        link = stack.pop()
        b, (rot, trans) = body_of[link], pose[link]
        for jn in model.children.get(link, []):
            j = joints[jn]
            if jn in index:
                frames[index[jn]] = (rot @ j.rotation, trans + rot @ j.translation)
                body_of[j.child], pose[j.child] = index[jn], (np.eye(3), np.zeros(3))
            else:
                r, p = _motion(j, position.get(jn, 0.0))
                body_of[j.child], pose[j.child] = b, (rot @ r, trans + rot @ p)
            stack.append(j.child)
    parts: list[list[Inertial]] = [[] for _ in kept]
    odd: list[str] = []  # moving links whose principal moments break the triangle inequality
    for link, b in body_of.items():
        inertial = model.inertials[link]
        if b < 0 or inertial is None:
            continue
        if _check_inertia(inertial.inertia, f"{path}: link {link!r} inertial inertia"):
            odd.append(link)
        rot, trans = pose[link]
        parts[b].append(Inertial(inertial.mass, trans + rot @ inertial.com,
                                 rot @ inertial.inertia @ rot.T))  # fmt: skip
    merged = []
    for name, ps in zip(kept, parts, strict=True):
        m = _merge(ps)
        if m.mass <= 0:
            raise UrdfError(
                f"{path}: the body moved by joint {name!r} has no mass (no <inertial> with a "
                "positive mass on its links)"
            )
        merged.append(m)
    # the tool: the link carrying the payload (on the last body)
    last = len(kept) - 1
    tool, tip = opts.tool, None
    if tool is None:
        link = joints[kept[-1]].child
        while len(model.children.get(link, [])) == 1:
            j = joints[model.children[link][0]]
            if j.kind != "fixed":
                break
            link = j.child
        if link != joints[kept[-1]].child:
            tool = link
    elif tool not in model.inertials:
        raise UrdfError(f"{path}: {_key('tool')} names no link {tool!r}")
    elif body_of[tool] != last:
        where = "the base" if body_of[tool] < 0 else f"the body of joint {kept[body_of[tool]]!r}"
        raise UrdfError(
            f"{path}: {_key('tool')} {tool!r} is not on the chain's last body (joint "
            f"{kept[-1]!r}) but on {where}"
        )
    payload = opts.payload
    if tool is not None:
        rot, trans = pose[tool]
        tip = trans + rot @ np.asarray(payload.com if payload is not None else (0.0, 0.0, 0.0))
    elif payload is not None and any(payload.com):
        tip = merged[-1].com + np.asarray(payload.com)
    notes = []
    if odd:
        many = f" and {len(odd) - 4} more" if len(odd) > 4 else ""
        notes.append(
            f"{path}: the principal moments of inertia of link{'s' if len(odd) > 1 else ''} "
            + ", ".join(repr(k) for k in odd[:4])
            + many
            + " break the triangle inequality (no real body has them): used as written"
        )
    if model.unused:
        listed = ", ".join(f"{k} x{v}" if v > 1 else k for k, v in model.unused.items())
        notes.append(f"{path}: not in the model (ignored): {listed}")
    moving = sum(m.mass for m in merged)
    if payload is None:
        high = _round(PAYLOAD_FRACTION * moving)
        payload = Payload((0.0, high), (0.0, 0.0, 0.0))
        notes.append(
            f"{path}: the payload is 0 to {high:g} kg (a quarter of the {moving:.4g} kg the "
            "joints move; set 'plant.payload' to the robot's rating)"
        )
    g = np.asarray(opts.gravity)
    kinds = [_MOVABLE[joints[j].kind] for j in kept]

    def stack_of(values):
        return np.stack([np.asarray(v, dtype=float) for v in values])

    params = rigid_body.RigidBodyParams(
        mass=np.asarray([m.mass for m in merged]),
        com=stack_of(m.com for m in merged),
        inertia=stack_of(m.inertia for m in merged),
        damping=np.asarray([joints[j].damping for j in kept]),
    )
    chain = rigid_body.Chain(
        axes=stack_of(joints[j].axis for j in kept),
        rotations=stack_of(f[0] for f in frames),
        translations=stack_of(f[1] for f in frames),
        gravity=g,
        lower=np.asarray([joints[j].lower for j in kept]),
        upper=np.asarray([joints[j].upper for j in kept]),
        params=params,
        joint_types=tuple(kinds),
        names=tuple(kept),
        velocity=np.asarray([joints[j].velocity for j in kept]),
    )
    locked = tuple((k, v) for k, v in position.items() if joints[k].mimic is None)
    resolved = Options(tuple(kept), locked, tuple(float(v) for v in g), tool, payload, model.sha256)
    return Reduced(chain, resolved, tip, tuple(notes))


def read_chain(
    path, *, joints: Sequence[str] | None = None, gravity=(0.0, 0.0, -9.81)
) -> tuple[rigid_body.Chain, str]:
    """The :class:`rigid_body.Chain` of a URDF file and the robot's name.

    ``joints`` names the movable joints to keep, root to tip; the others are locked at zero
    (clipped into their limits). By default every movable joint moves.
    """
    model = read_model(path)
    opts = options({"urdf": str(path), "joints": joints, "gravity": list(gravity)})
    return reduce(model, opts).chain, model.name


def _as_jax(chain, params) -> rigid_body.Chain:
    """The chain as read (numpy) with JAX arrays, and ``params`` as its parameters."""
    return rigid_body.Chain(
        axes=jnp.asarray(chain.axes),
        rotations=jnp.asarray(chain.rotations),
        translations=jnp.asarray(chain.translations),
        gravity=jnp.asarray(chain.gravity),
        lower=jnp.asarray(chain.lower),
        upper=jnp.asarray(chain.upper),
        params=rigid_body.RigidBodyParams(*(jnp.asarray(v) for v in params)),
        joint_types=chain.joint_types,
        names=chain.names,
        velocity=None if chain.velocity is None else jnp.asarray(chain.velocity),
    )


def from_urdf(
    path, *, joints: Sequence[str] | None = None, gravity=(0.0, 0.0, -9.81)
) -> tuple[Plant, rigid_body.RigidBodyParams]:
    """The :class:`Plant` of a URDF file's kept joints (:func:`read_chain`) and its nominal
    parameters (the file's masses, centres of mass, inertias and damping), as JAX arrays.

    ``gravity`` is the gravitational acceleration in the root link's frame. The plant's axes
    are the kept joints' names; its valid region is the joints' position and speed limits.
    """
    chain, name = read_chain(path, joints=joints, gravity=gravity)
    chain = _as_jax(chain, chain.params)
    return rigid_body.plant(chain, name=name)


# ------------------------------------------------------------------ the plant the commands take

#: The default distribution's spread of each body's mass and each joint's damping, relative to
#: the file's values (docs/urdf.md#in-a-config).
SPREAD = 0.2
#: The default payload's upper end, as a fraction of the mass the kept joints move (the bodies'
#: masses summed); ``plant.payload`` replaces it with the robot's rating.
PAYLOAD_FRACTION = 0.25
#: The default scenario's reference: frequency [Hz], and amplitude as at most a fraction of each
#: joint's range, at most ``AMPLITUDE`` (rad, or m for a prismatic joint), and at most
#: ``SPEED_FRACTION`` of the joint's speed limit at its peak speed.
FREQUENCY, RANGE_FRACTION, SPEED_FRACTION = 0.5, 0.2, 0.5
AMPLITUDE = {rigid_body.REVOLUTE: 0.5, rigid_body.PRISMATIC: 0.1}
#: The default disturbance: harmonics [Hz] and their amplitudes as fractions of each joint's
#: torque scale. The first, at 0 Hz, is each joint's constant load: its value is
#: ``a_i sin(phase)``, within ``BIAS_FRACTION`` of the joint's own torque scale as the
#: distribution draws the phase (a common ``distribution.bias`` would be one range for joints
#: whose torques differ by orders of magnitude).
BIAS_FRACTION = 0.1
HARMONICS, HARMONIC_FRACTIONS = (0.0, 1.0, 10.0), (BIAS_FRACTION, 0.2, 0.05)


def param_names(n: int) -> tuple[str, ...]:
    """The fields of a URDF plant's parameters: each body's mass ``m1..mn`` [kg], each joint's
    damping ``f1..fn`` and the ``payload`` [kg] at the tool."""
    return (
        *(f"m{i + 1}" for i in range(n)),
        *(f"f{i + 1}" for i in range(n)),
        "payload",
    )


class UrdfPlant:
    """A URDF chain as the commands' plant: its parameters one scalar each (a NamedTuple of
    ``m1..mn``, ``f1..fn``, ``payload``, :func:`param_names`), so the distribution, the
    sampling and the worst-case search treat them as any plant's. :meth:`rigid` turns them
    into the chain's :class:`~dobjax.plants.rigid_body.RigidBodyParams`: body ``i``'s mass is
    ``m_i`` and its rotational inertia the file's scaled by ``m_i`` over the file's mass (the
    same shape, denser), its centre of mass the file's; the damping is ``f_i``; the payload is a
    point mass at the tool (``tip``, in the last body's frame), or at the last body's centre of
    mass where there is none, merged into the last body by the parallel-axis theorem."""

    def __init__(
        self, path: Path, chain: rigid_body.Chain, name: str, tip, payload=None, efforts=None
    ):
        n = chain.dof
        self.efforts = None if efforts is None else tuple(float(e) for e in efforts)
        self.path, self.name, self.chain = path, name, chain
        base = chain.params
        self.mass0 = jnp.asarray(base.mass)
        self.com0 = jnp.asarray(base.com)
        self.inertia0 = jnp.asarray(base.inertia)
        self.tip = jnp.asarray(base.com[-1] if tip is None else tip)
        if payload is None:
            payload = Payload((0.0, _round(PAYLOAD_FRACTION * float(np.sum(base.mass)))),
                              (0.0, 0.0, 0.0))  # fmt: skip
        self.payload = payload
        fields = [(f, float) for f in param_names(n)]
        self.params_type = NamedTuple(f"{_identifier(name)}Params", fields)
        # the design model: the file's masses and damping, the payload's mid-range
        self.nominal = self.params_type(
            *(float(m) for m in base.mass), *(float(f) for f in base.damping),
            0.5 * (payload.mass[0] + payload.mass[1]),
        )  # fmt: skip
        geometry = _as_jax(chain, base)
        self.geometry = geometry
        rigid_plant, _ = rigid_body.plant(geometry, name=name)
        rigid = self.rigid

        def dynamics(params, x, u, d):
            return rigid_plant.dynamics(rigid(params), x, u, d)

        def inverse(params, x, v):
            return rigid_plant.inverse(rigid(params), x, v)

        def response(params, x, w):
            return rigid_plant.input_response(rigid(params), x, w)

        self.plant = make_plant(
            name, n, dynamics, inverse, axes=rigid_plant.axes,
            out_of_range=rigid_plant.out_of_range, input_response=response,
            rolled_stages=rigid_plant.rolled_stages,
        )  # fmt: skip

    def rigid(self, p) -> rigid_body.RigidBodyParams:
        """The chain's parameters of the scalar parameters ``p`` (class docstring)."""
        n = self.chain.dof
        values = tuple(p)
        mass = jnp.stack([jnp.asarray(v) for v in values[:n]])
        damping = jnp.stack([jnp.asarray(v) for v in values[n : 2 * n]])
        payload = jnp.asarray(values[2 * n])
        inertia = self.inertia0 * (mass / self.mass0)[:, None, None]
        m_last, c_last = mass[-1], self.com0[-1]
        total = m_last + payload
        com = (m_last * c_last + payload * self.tip) / total
        eye = jnp.eye(3)

        def shift(m, r):  # the parallel-axis term of a mass m at r from the centre
            return m * (jnp.dot(r, r) * eye - jnp.outer(r, r))

        i_last = inertia[-1] + shift(m_last, c_last - com) + shift(payload, self.tip - com)
        return rigid_body.RigidBodyParams(
            mass=mass.at[-1].set(total),
            com=self.com0.at[-1].set(com),
            inertia=inertia.at[-1].set(i_last),
            damping=damping,
        )

    def payload_high(self) -> float:
        return float(self.payload.mass[1])

    def reference(self) -> Reference:
        """Each joint's sinusoid: around the middle of its range (0 without one), of amplitude at
        most :data:`RANGE_FRACTION` of its range, :data:`AMPLITUDE`, and a peak speed of
        :data:`SPEED_FRACTION` of its speed limit, at :data:`FREQUENCY`, the joints a quarter
        period apart."""
        c = self.chain
        lower, upper = np.asarray(c.lower), np.asarray(c.upper)
        finite = np.isfinite(lower) & np.isfinite(upper)
        offset = np.where(
            finite, 0.5 * (np.where(finite, lower, 0) + np.where(finite, upper, 0)), 0
        )
        cap = np.array([AMPLITUDE[k] for k in c.joint_types])
        span = np.where(finite, np.where(finite, upper - lower, 0) * RANGE_FRACTION, np.inf)
        speed = np.asarray(c.velocity) * SPEED_FRACTION / (2 * math.pi * FREQUENCY)
        n = c.dof
        return Reference(
            offset=jnp.asarray(offset),
            amplitude=jnp.asarray(np.minimum(np.minimum(cap, span), speed)),
            frequency=jnp.full(n, FREQUENCY),
            phase=jnp.asarray(np.arange(n) * 0.5 * math.pi),
        )

    def torque_scale(self, params=None) -> np.ndarray:
        """Each joint's torque scale at the reference's centre: the larger of the gravity torque
        and the torque that gives the reference's peak acceleration on the diagonal of M."""
        params = self.nominal if params is None else params
        ref = self.reference()
        q = jnp.asarray(ref.offset)
        rp = self.rigid(params)
        zero = jnp.zeros(self.chain.dof)
        gravity = np.abs(np.asarray(_RNEA(self.geometry, rp, q, zero, zero)))
        m = np.asarray(_MASS(self.geometry, rp, q))
        peak = np.asarray(ref.amplitude) * (2 * math.pi * FREQUENCY) ** 2
        return np.maximum(gravity, np.diag(m) * peak)

    def centre(self):
        """The parameters at the centre of the default distribution: the nominal ones (the
        payload's mid-range)."""
        return self.nominal

    def scenario(self) -> Scenario:
        """The default scenario, at the distribution's centre: :meth:`reference`, and per joint
        harmonics at :data:`HARMONICS` of :data:`HARMONIC_FRACTIONS` of its torque scale (at
        phase 0 the constant load, ``a sin(0)``, is zero)."""
        s = self.torque_scale(self.centre())
        n = self.chain.dof
        disturbance = Disturbance(
            bias=jnp.zeros(n),
            amplitude=jnp.asarray(np.outer(s, HARMONIC_FRACTIONS)),
            frequency=jnp.asarray(np.tile(HARMONICS, (n, 1))),
            phase=jnp.zeros((n, len(HARMONICS))),
        )
        params = self.params_type(*(jnp.asarray(v) for v in self.centre()))
        return Scenario(params, self.reference(), disturbance, jnp.zeros(2 * n))

    def distribution(self) -> dict:
        """The JSON defaults of the config's ``"distribution"``: each mass and damping within
        :data:`SPREAD` of the file's, the payload over its range, the disturbance's harmonics
        scaled as the arm's (so each joint's constant load is within about
        :data:`BIAS_FRACTION` of its own torque scale) and no common bias."""
        n = self.chain.dof

        def spread(v):
            return [_round((1 - SPREAD) * v), _round((1 + SPREAD) * v)] if v > 0 else 0.0

        params = {}
        for i in range(n):
            params[f"m{i + 1}"] = spread(float(self.mass0[i]))
        for i in range(n):
            params[f"f{i + 1}"] = spread(float(self.nominal[n + i]))
        low, high = self.payload.mass
        params["payload"] = [_round(low), _round(high)] if high > low else _round(low)
        return {
            "params": params,
            "amplitude_scale": [0.75, 1.25],
            "frequency_scale": [0.9, 1.1],
            "phase": [0.0, 2.0 * math.pi],
            "bias": 0.0,
        }

    def inertia_at_start(self) -> np.ndarray:
        """The diagonal of the nominal mass matrix at the default scenario's start."""
        ref = self.reference()
        q = jnp.asarray(ref.offset) + jnp.asarray(ref.amplitude) * jnp.sin(jnp.asarray(ref.phase))
        rp = self.rigid(self.nominal)
        m = np.asarray(_MASS(self.geometry, rp, q))
        if not (np.all(np.isfinite(m)) and np.all(np.linalg.eigvalsh(m) > 0)):
            raise UrdfError(
                f"{self.path}: the mass matrix of the kept joints is not positive definite at "
                "the default scenario's start (a joint moves no inertia)"
            )
        return np.diag(m)

    def input_limit(self) -> tuple[float, ...] | None:
        """The kept joints' effort limits [N m or N], the default ``actuator.limit``; None
        where a joint states none (or 0)."""
        if self.efforts is None or not all(e > 0 for e in self.efforts):
            return None
        return self.efforts

    def units(self) -> tuple[str, ...]:
        return tuple("m" if k == rigid_body.PRISMATIC else "rad" for k in self.chain.joint_types)


# compiled once per number and kinds of joints (the spec's scenario and start read them; eager
# code is slow): the joints' names, static, are dropped so that robots alike share a program
_RNEA_JIT, _MASS_JIT = jax.jit(rigid_body.rnea), jax.jit(rigid_body.mass_matrix)


def _unnamed(chain: rigid_body.Chain) -> rigid_body.Chain:
    import dataclasses

    return dataclasses.replace(chain, names=())


def _RNEA(chain, *args):
    return _RNEA_JIT(_unnamed(chain), *args)


def _MASS(chain, *args):
    return _MASS_JIT(_unnamed(chain), *args)


def _round(v: float) -> float:
    """A default's number to 4 significant digits (the table of keys stays readable)."""
    return float(f"{v:.4g}")


def _identifier(name: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in name.title())
    return out if out and out[0].isalpha() else "Urdf" + out


# ------------------------------------------------------------------ the spec, cached

#: The models read so far: by resolved path, with the file's modification time and size.
_MODELS: dict[str, tuple[tuple[int, int], Model]] = {}
#: The specs built so far: by (resolved path, file version, resolved options).
_CACHE: dict[tuple, Any] = {}
#: The notes already printed (once per process).
_PRINTED: set[str] = set()


def _model(ref) -> Model:
    path = Path(_urdf_path(ref))
    try:
        st = path.stat()
    except OSError:
        raise UrdfError(f"no URDF file at {str(path)!r} (config key 'plant.urdf')") from None
    key, stamp = str(path.resolve()), (st.st_mtime_ns, st.st_size)
    hit = _MODELS.get(key)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    model = read_model(path)
    _MODELS[key] = (stamp, model)
    return model


def _options_json(o: Options, urdf: str) -> dict:
    """The resolved options as the config records them (``plant``'s JSON form)."""
    return {
        "urdf": urdf,
        "sha256": o.sha256,
        "joints": list(o.joints),
        "lock": dict(o.lock),
        "gravity": list(o.gravity),
        "tool": o.tool,
        "payload": {"mass": list(o.payload.mass), "com": list(o.payload.com)},
    }


def resolve(ref) -> tuple[dict, Any]:
    """``(record, spec)`` of a ``plant`` object: its JSON form with every default filled (what
    the config records and ``dobjax config`` shows) and its
    :class:`~tuning.plantspec.PlantSpec`."""
    spec = plant_spec(ref)
    return _options_json(spec.urdf_options, ref["urdf"]), spec


def identity(ref) -> tuple:
    """What makes two ``plant`` objects the same robot: the resolved file, its content (the
    recorded SHA-256, or the file's), and the resolved joints, locks, gravity and tool."""
    spec = plant_spec({k: v for k, v in ref.items() if k != "sha256"})
    o = spec.urdf_options
    sha = ref.get("sha256") or o.sha256
    return (str(Path(ref["urdf"]).resolve()), sha, o.joints, o.lock, o.gravity, o.tool,
            o.payload.com)  # fmt: skip


def print_notes(spec) -> None:
    """Prints the spec's notes on stderr, each once per process."""
    for note in getattr(spec, "notes", ()) or ():
        if note not in _PRINTED:
            _PRINTED.add(note)
            print(f"note: {note}", file=sys.stderr)


def plant_spec(ref):
    """The :class:`tuning.plants.PlantSpec` of a config's ``"plant": {"urdf": path, ...}`` (a
    path relative to the current folder), built once per file version and resolved options and
    cached. :class:`UrdfError` for a file or an option it cannot use, one line."""
    from tuning.plantspec import PlantSpec

    opts = options(ref)
    model = _model(ref)
    reduced = reduce(model, opts)
    path = Path(ref["urdf"])
    o = reduced.options
    key = (str(path.resolve()), model.sha256, o)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    chain = reduced.chain
    efforts = [model.joints[j].effort for j in o.joints]
    u = UrdfPlant(path, chain, model.name, reduced.tip, o.payload, efforts)
    n = chain.dof
    spec = PlantSpec(
        model.name,
        u.plant,
        u.nominal,
        u.scenario,
        u.distribution(),
        frozenset(f"m{i + 1}" for i in range(n)),
        (1.0,) * n,
        f"the URDF robot {model.name!r} ({path})",
        units=u.units(),
        inertia=tuple(float(v) for v in u.inertia_at_start()),
        input_limit=u.input_limit(),
        bounds=rigid_body.state_bounds(chain),
        urdf_options=o,
        notes=reduced.notes,
    )
    _CACHE[key] = spec
    return spec
