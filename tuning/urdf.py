"""A plant from a URDF file: a fixed-base serial chain read with the standard library.

:func:`from_urdf` parses the file (``xml.etree.ElementTree``), walks the chain from its root
link, merges the links behind ``fixed`` joints into their parents (their inertias moved by
rotation and the parallel-axis theorem) and hands the geometry and the nominal inertial
parameters to :mod:`dobjax.plants.rigid_body`. Revolute and prismatic joints are movable,
``continuous`` joints are revolute joints without limits; the joint limits become the plant's
valid region. What it refuses is a :class:`UrdfError`, one line naming the problem. The
conventions: docs/urdf.md.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax.plants import rigid_body
from dobjax.plants.base import Plant, make_plant
from dobjax.scenario import Disturbance, Reference, Scenario
from tuning.errors import UserError

__all__ = ["UrdfError", "UrdfPlant", "from_urdf", "plant_spec", "read_chain"]

_MOVABLE = {"revolute": rigid_body.REVOLUTE, "continuous": rigid_body.REVOLUTE}
_MOVABLE["prismatic"] = rigid_body.PRISMATIC
_REFUSED = ("floating", "planar")


class UrdfError(UserError, ValueError):
    """A URDF file this toolkit cannot read as a fixed-base serial chain; one line says why."""


def _floats(text: str | None, count: int, default: Sequence[float], where: str) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=float)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise UrdfError(f"{where}: not {count} numbers: {text!r}") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{where}: not {count} finite numbers: {text!r}")
    return np.asarray(values)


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


def _inertial(link: ET.Element) -> tuple[float, np.ndarray, np.ndarray] | None:
    """``(mass, com, inertia about the com)`` of a link in its own frame, or None."""
    where = f"link {link.get('name')!r} inertial"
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
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    ixx, ixy, ixz, iyy, iyz, izz = (_number(inertia_el, k, f"{where} inertia", 0.0) for k in keys)
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return mass, com, rot @ inertia @ rot.T


def _merge(bodies):
    """One ``(mass, com, inertia)`` from several in the same frame (parallel-axis theorem)."""
    mass = sum(m for m, _, _ in bodies)
    if mass <= 0:
        return 0.0, np.zeros(3), sum((i for _, _, i in bodies), np.zeros((3, 3)))
    com = sum(m * c for m, c, _ in bodies) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in bodies:
        r = c - com
        inertia = inertia + i + m * (r @ r * np.eye(3) - np.outer(r, r))
    return mass, com, inertia


def _parse(path: Path) -> ET.Element:
    if not path.is_file():
        raise UrdfError(f"no URDF file at {str(path)!r}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise UrdfError(f"{path}: malformed XML ({exc})") from None
    if root.tag != "robot":
        raise UrdfError(f"{path}: the root element is <{root.tag}>, not <robot>")
    return root


def _chain_joints(root: ET.Element, path: Path):
    """The links by name and the joints in order from the root link to the tip."""
    links = {}
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise UrdfError(f"{path}: a <link> without a name")
        if name in links:
            raise UrdfError(f"{path}: link {name!r} is defined twice")
        links[name] = link
    if not links:
        raise UrdfError(f"{path}: no <link>")
    by_parent: dict[str, list[ET.Element]] = {}
    parent_of: dict[str, str] = {}
    for joint in root.findall("joint"):
        name, kind = joint.get("name"), joint.get("type")
        if not name:
            raise UrdfError(f"{path}: a <joint> without a name")
        if kind in _REFUSED:
            raise UrdfError(f"{path}: joint {name!r} is {kind}; only fixed-base chains are read")
        if kind not in (*_MOVABLE, "fixed"):
            raise UrdfError(f"{path}: joint {name!r} has the unknown type {kind!r}")
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise UrdfError(f"{path}: joint {name!r} needs a <parent> and a <child>")
        p, c = parent.get("link"), child.get("link")
        for role, link in (("parent", p), ("child", c)):
            if link not in links:
                raise UrdfError(f"{path}: joint {name!r} names the unknown {role} link {link!r}")
        if c in parent_of:
            raise UrdfError(f"{path}: link {c!r} has two parent joints (a closed chain)")
        parent_of[c] = p
        by_parent.setdefault(p, []).append(joint)
    roots = [name for name in links if name not in parent_of]
    if not roots:
        raise UrdfError(f"{path}: every link has a parent (a closed chain)")
    if len(roots) > 1:
        raise UrdfError(f"{path}: {len(roots)} root links {roots} (not one connected chain)")
    order, link, seen = [], roots[0], {roots[0]}
    while link in by_parent:
        children = by_parent[link]
        if len(children) > 1:
            names = [j.get("name") for j in children]
            raise UrdfError(f"{path}: link {link!r} branches into joints {names} (not a chain)")
        joint = children[0]
        link = joint.find("child").get("link")
        if link in seen:
            raise UrdfError(f"{path}: link {link!r} closes a loop (a closed chain)")
        seen.add(link)
        order.append(joint)
    if len(seen) != len(links):
        raise UrdfError(f"{path}: links {sorted(set(links) - seen)} are not on the chain (a loop)")
    return links, order


def read_chain(
    path, *, joints: Sequence[str] | None = None, gravity=(0.0, 0.0, -9.81)
) -> tuple[rigid_body.Chain, str]:
    """The :class:`rigid_body.Chain` of a URDF file and the robot's name.

    ``joints`` names the movable joints to keep, in chain order; the others are locked at zero
    (treated as ``fixed``). By default every revolute, continuous and prismatic joint moves.
    """
    chain, name, _ = _read(path, joints, gravity)
    return chain, name


def _read(path, joints, gravity) -> tuple[rigid_body.Chain, str, np.ndarray | None]:
    """:func:`read_chain`, and the origin of the chain's last link in the last body's frame
    where fixed joints follow the last movable one (a tool frame; None where none does)."""
    path = Path(path)
    root = _parse(path)
    links, order = _chain_joints(root, path)
    movable = [j.get("name") for j in order if j.get("type") in _MOVABLE]
    if joints is not None:
        joints = list(joints)
        unknown = [j for j in joints if j not in movable]
        if unknown:
            raise UrdfError(f"{path}: {unknown} are not movable joints of the chain {movable}")
        if joints != [j for j in movable if j in joints]:
            raise UrdfError(f"{path}: joints {joints} are not in chain order {movable}")
        movable = joints
    if not movable:
        raise UrdfError(f"{path}: the chain has no movable joint")
    g = np.asarray(gravity, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise UrdfError(f"gravity must be 3 finite numbers: {gravity!r}")

    # Walk the chain: (R, p) is the current link's frame in the frame of the body it belongs to
    # (the base before the first movable joint).
    rot, trans = np.eye(3), np.zeros(3)
    bodies: list[dict] = []
    tip = None
    for joint in order:
        name = joint.get("name")
        where = f"joint {name!r}"
        r0, p0 = _origin(joint, where)
        child = links[joint.find("child").get("link")]
        r_joint, p_joint = rot @ r0, trans + rot @ p0  # the joint frame in the body's frame
        if name in movable:
            kind = _MOVABLE[joint.get("type")]
            axis_el = joint.find("axis")
            axis = _floats(None if axis_el is None else axis_el.get("xyz"), 3, (1, 0, 0), where)
            norm = float(np.linalg.norm(axis))
            if norm == 0.0:
                raise UrdfError(f"{path}: {where} has a zero axis")
            lower, upper = -math.inf, math.inf
            if joint.get("type") != "continuous":
                limit = joint.find("limit")
                if limit is not None:
                    lower = _number(limit, "lower", f"{where} limit", 0.0)
                    upper = _number(limit, "upper", f"{where} limit", 0.0)
                    if lower == upper == 0.0:  # URDF's default: no range given
                        lower, upper = -math.inf, math.inf
                    elif lower > upper:
                        raise UrdfError(f"{path}: {where} has lower limit {lower} > {upper}")
            dyn = joint.find("dynamics")
            damping = 0.0 if dyn is None else _number(dyn, "damping", f"{where} dynamics", 0.0)
            if damping < 0:
                raise UrdfError(f"{path}: {where} has negative damping {damping}")
            inertial = _inertial(child)
            if inertial is None:
                raise UrdfError(
                    f"{path}: link {child.get('name')!r} (moved by {where}) has no <inertial>"
                )
            bodies.append(
                dict(
                    name=name,
                    kind=kind,
                    axis=axis / norm,
                    rotation=r_joint,
                    translation=p_joint,
                    lower=lower,
                    upper=upper,
                    damping=damping,
                    parts=[inertial],
                )
            )
            rot, trans = np.eye(3), np.zeros(3)
            tip = None
        else:  # fixed (or locked): the child link belongs to the current body
            rot, trans = r_joint, p_joint
            tip = trans if bodies else None
            inertial = _inertial(child)
            if inertial is not None and bodies:
                m, c, i = inertial
                bodies[-1]["parts"].append((m, trans + rot @ c, rot @ i @ rot.T))
    masses, coms, inertias = [], [], []
    for body in bodies:
        m, c, i = _merge(body["parts"])
        if m <= 0:
            raise UrdfError(f"{path}: the body moved by joint {body['name']!r} has no mass")
        masses.append(m)
        coms.append(c)
        inertias.append(i)

    def stack(key):
        return np.stack([np.asarray(b[key], dtype=float) for b in bodies])

    params = rigid_body.RigidBodyParams(
        mass=np.asarray(masses),
        com=np.stack(coms),
        inertia=np.stack(inertias),
        damping=stack("damping"),
    )
    chain = rigid_body.Chain(
        axes=stack("axis"),
        rotations=stack("rotation"),
        translations=stack("translation"),
        gravity=g,
        lower=stack("lower"),
        upper=stack("upper"),
        params=params,
        joint_types=tuple(b["kind"] for b in bodies),
        names=tuple(b["name"] for b in bodies),
    )
    return chain, root.get("name") or path.stem, tip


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
    )


def from_urdf(
    path, *, joints: Sequence[str] | None = None, gravity=(0.0, 0.0, -9.81)
) -> tuple[Plant, rigid_body.RigidBodyParams]:
    """The :class:`Plant` of a fixed-base serial chain in a URDF file and its nominal
    parameters (the file's masses, centres of mass, inertias and damping), as JAX arrays.

    ``gravity`` is the gravitational acceleration in the root link's frame. The plant's axes
    are the movable joints' names; its valid region is the joints' limits.
    """
    chain, name = read_chain(path, joints=joints, gravity=gravity)
    chain = _as_jax(chain, chain.params)
    return rigid_body.plant(chain, name=name)


# ------------------------------------------------------------------ the plant the commands take

#: The default distribution's spread of each body's mass and each joint's damping, relative to
#: the file's values (docs/urdf.md#in-a-config).
SPREAD = 0.2
#: The default payload's upper end, as a fraction of the last body's mass.
PAYLOAD_FRACTION = 0.5
#: The default scenario's reference: frequency [Hz], and amplitude as at most a fraction of each
#: joint's range, at most ``AMPLITUDE`` (rad, or m for a prismatic joint).
FREQUENCY, RANGE_FRACTION = 0.5, 0.2
AMPLITUDE = {rigid_body.REVOLUTE: 0.5, rigid_body.PRISMATIC: 0.1}
#: The default disturbance: harmonics [Hz] and their amplitudes as fractions of each joint's
#: torque scale; the bias's range as a fraction of the smallest joint's.
HARMONICS, HARMONIC_FRACTIONS, BIAS_FRACTION = (1.0, 10.0), (0.2, 0.05), 0.1


def param_names(n: int) -> tuple[str, ...]:
    """The fields of a URDF plant's parameters: each body's mass ``m1..mn`` [kg], each joint's
    damping ``f1..fn`` and the ``payload`` [kg] on the last body."""
    return (
        *(f"m{i + 1}" for i in range(n)),
        *(f"f{i + 1}" for i in range(n)),
        "payload",
    )


class UrdfPlant:
    """A URDF chain as the commands' plant: its parameters one scalar each (a NamedTuple of
    ``m1..mn``, ``f1..fn``, ``payload``, :func:`param_names`), so the distribution, the sampling
    and the worst-case search treat them as any plant's. :meth:`rigid` turns them into the
    chain's :class:`~dobjax.plants.rigid_body.RigidBodyParams`: body ``i``'s mass is ``m_i`` and
    its rotational inertia the file's scaled by ``m_i`` over the file's mass (the same shape,
    denser), its centre of mass the file's; the damping is ``f_i``; the payload is a point mass
    at the tool frame (the last link behind fixed joints), or at the last body's centre of mass
    where the chain has none, merged into the last body by the parallel-axis theorem."""

    def __init__(self, path: Path, chain: rigid_body.Chain, name: str, tip) -> None:
        n = chain.dof
        self.path, self.name, self.chain = path, name, chain
        base = chain.params
        self.mass0 = jnp.asarray(base.mass)
        self.com0 = jnp.asarray(base.com)
        self.inertia0 = jnp.asarray(base.inertia)
        self.tip = jnp.asarray(base.com[-1] if tip is None else tip)
        fields = [(f, float) for f in param_names(n)]
        self.params_type = NamedTuple(f"{_identifier(name)}Params", fields)
        self.nominal = self.params_type(
            *(float(m) for m in base.mass), *(float(f) for f in base.damping), 0.0
        )
        geometry = _as_jax(chain, base)
        self.geometry = geometry
        rigid_plant, _ = rigid_body.plant(geometry, name=name)
        rigid = self.rigid

        def dynamics(params, x, u, d):
            return rigid_plant.dynamics(rigid(params), x, u, d)

        def inverse(params, x, v):
            return rigid_plant.inverse(rigid(params), x, v)

        self.plant = make_plant(
            name, n, dynamics, inverse, axes=rigid_plant.axes,
            out_of_range=rigid_plant.out_of_range,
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
        return PAYLOAD_FRACTION * float(self.mass0[-1])

    def reference(self) -> Reference:
        """Each joint's sinusoid: around the middle of its range (0 without one), an amplitude of
        at most :data:`RANGE_FRACTION` of its range and :data:`AMPLITUDE`, at
        :data:`FREQUENCY`, the joints a quarter period apart."""
        c = self.chain
        lower, upper = np.asarray(c.lower), np.asarray(c.upper)
        finite = np.isfinite(lower) & np.isfinite(upper)
        offset = np.where(
            finite, 0.5 * (np.where(finite, lower, 0) + np.where(finite, upper, 0)), 0
        )
        cap = np.array([AMPLITUDE[k] for k in c.joint_types])
        span = np.where(finite, np.where(finite, upper - lower, 0) * RANGE_FRACTION, np.inf)
        n = c.dof
        return Reference(
            offset=jnp.asarray(offset),
            amplitude=jnp.asarray(np.minimum(cap, span)),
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
        """The parameters at the centre of the default distribution (half the payload)."""
        return self.nominal._replace(payload=0.5 * self.payload_high())

    def scenario(self) -> Scenario:
        """The default scenario, at the distribution's centre: :meth:`reference`, and per joint
        harmonics at :data:`HARMONICS` of :data:`HARMONIC_FRACTIONS` of its torque scale."""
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
        :data:`SPREAD` of the file's, the payload in ``[0, PAYLOAD_FRACTION m_n]``, the
        disturbance's harmonics scaled as the arm's and a bias of :data:`BIAS_FRACTION` of the
        smallest torque scale."""
        n = self.chain.dof

        def spread(v):
            return [_round((1 - SPREAD) * v), _round((1 + SPREAD) * v)] if v > 0 else 0.0

        params = {}
        for i in range(n):
            params[f"m{i + 1}"] = spread(float(self.mass0[i]))
        for i in range(n):
            params[f"f{i + 1}"] = spread(float(self.nominal[n + i]))
        params["payload"] = [0.0, _round(self.payload_high())]
        b = _round(BIAS_FRACTION * float(np.min(self.torque_scale(self.centre()))))
        return {
            "params": params,
            "amplitude_scale": [0.75, 1.25],
            "frequency_scale": [0.9, 1.1],
            "phase": [0.0, 2.0 * math.pi],
            "bias": [-b, b],
        }

    def inertia_at_start(self) -> np.ndarray:
        """The diagonal of the nominal mass matrix at the default scenario's start."""
        ref = self.reference()
        q = jnp.asarray(ref.offset) + jnp.asarray(ref.amplitude) * jnp.sin(jnp.asarray(ref.phase))
        rp = self.rigid(self.nominal)
        return np.diag(np.asarray(_MASS(self.geometry, rp, q)))

    def units(self) -> tuple[str, ...]:
        return tuple("m" if k == rigid_body.PRISMATIC else "rad" for k in self.chain.joint_types)


# compiled once each (the spec's scenario and start read them; eager scans are slow)
_RNEA, _MASS = jax.jit(rigid_body.rnea), jax.jit(rigid_body.mass_matrix)


def _round(v: float) -> float:
    """A default's number to 4 significant digits (the table of keys stays readable)."""
    return float(f"{v:.4g}")


def _identifier(name: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in name.title())
    return out if out and out[0].isalpha() else "Urdf" + out


#: The plants built so far: by resolved path, with the file's modification time and size.
_CACHE: dict[str, tuple[tuple[int, int], object]] = {}


def plant_spec(ref):
    """The :class:`tuning.plants.PlantSpec` of a config's ``"plant": {"urdf": path}`` (a path
    relative to the current folder), built once per file version (its modification time and
    size) and cached. :class:`UrdfError` for a file it cannot read, one line."""
    from tuning.plantspec import PlantSpec

    path = Path(_urdf_path(ref))
    try:
        st = path.stat()
    except OSError:
        raise UrdfError(f"no URDF file at {str(path)!r} (config key 'plant.urdf')") from None
    key, stamp = str(path.resolve()), (st.st_mtime_ns, st.st_size)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    chain, name, tip = _read(path, None, (0.0, 0.0, -9.81))
    u = UrdfPlant(path, chain, name, tip)
    n = chain.dof
    spec = PlantSpec(
        name,
        u.plant,
        u.nominal,
        u.scenario,
        u.distribution(),
        frozenset(f"m{i + 1}" for i in range(n)),
        (1.0,) * n,
        f"the URDF robot {name!r} ({path})",
        units=u.units(),
        inertia=tuple(float(v) for v in u.inertia_at_start()),
    )
    _CACHE[key] = (stamp, spec)
    return spec


def _urdf_path(ref) -> str:
    if not isinstance(ref, Mapping) or set(ref) != {"urdf"}:
        extra = sorted(set(ref) - {"urdf"}) if isinstance(ref, Mapping) else []
        if extra:
            raise UrdfError(f"unknown config key 'plant.{extra[0]}'")
        raise UrdfError('config key \'plant\' must be a plant\'s name or {"urdf": "path"}')
    path = ref["urdf"]
    if not isinstance(path, str) or not path:
        raise UrdfError("config key 'plant.urdf' must be the path of a URDF file")
    return path
