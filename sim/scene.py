"""A MuJoCo scene for one grasp trial: table, object of convex hulls, hand on a floating base.

Built with :class:`mujoco.MjSpec` once per (object, hand) and reset between trials. The object is a
free body whose frame is the object's mesh frame, resting upright on the table by its bounds (so a
grasp pose in the object frame maps to the world by the object's pose). The hand's model file is
attached to a free "hand base" body that follows a mocap body through a weld; the hand is gravity
compensated.

Contact settings (:data:`CONTACT`), chosen by slip measured in ``benchmarks/bench_trial.py`` (2 s hold
with a +-3 cm, 2 Hz shake, 100 g objects, 5 seeds, max over seeds): elliptic cones with ``impratio``
10 and four noslip iterations keep slip to 0.009 mm (box, top grasp), 0.85 mm (mug by its handle:
it turns 0.97 deg about the pinch; 0.55 mm and 0.62 deg without noslip) and 0.05 mm (hammer by its
handle; 0.57 mm without noslip); with ``impratio`` 1 and no noslip the mug slips 2.1 mm and the
hammer 4.7 mm, with pyramidal cones 2.9 mm and 7.3 mm. Noslip is on because without it held objects
creep out of the pads over a trial (real meshes, planned grasps: BENCHMARKS.md, "Noslip on"); it
costs about x1.5 the time of a trial (x1.46 for a whole process of 30 trials, scene included; one or
two iterations cost nearly as much as four). The pads get torsional friction (condim 4, 5 mm):
without it the pinched hammer turns 6.9 deg, not 0.24.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from planner.errors import MeshError, SimulationError
from sim.camera import look_at
from sim.hands import Hand, HandBinding, load_hand

__all__ = ["ContactSettings", "CONTACT", "Scene", "build_scene", "object_hulls", "DEFAULT_DENSITY"]

#: Default object density, kg/m^3 (hollow everyday objects are far lighter than their solid volume).
DEFAULT_DENSITY = 500.0

_HAND_PREFIX = "hand/"
_TABLE_HALF = (0.4, 0.4, 0.02)  # table half extents, metres; top at z = 0
_REST_GAP = 2e-4  # the object starts this far above the table, metres
_PARK_HEIGHT = 0.6  # hand base height when parked out of the way, metres
_CONTACT_FOUND_FORCE = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (
    1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE)
)
_CONTACT_NETFORCE = 3  # contact sensor reduce mode "netforce"


@dataclass(frozen=True)
class ContactSettings:
    """Solver and contact options of a grasp scene.

    Attributes:
        timestep: physics step, seconds.
        cone: "elliptic" or "pyramidal" friction cones.
        impratio: frictional-to-normal impedance ratio (higher: less slip, elliptic cones).
        noslip_iterations: post-solve noslip iterations (0 = off).
        object_friction: (3,) sliding, torsional, rolling friction of the object's geoms.
        object_condim: contact dimensionality of the object's geoms (3 or 4 with torsional friction).
        pad_condim: contact dimensionality of the hand's pad geoms; pads have priority in the
            Menagerie models, so their condim and friction are the ones used against the object.
        pad_torsional: torsional friction of the pads, metres (torque = this x normal force); a
            uniform-pressure disc of radius a gives 2/3 mu a, ~5 mm for a 1 cm patch at mu 0.7.
        weld_solref: (2,) time constant (s) and damping ratio of the weld that drives the hand.
    """

    timestep: float = 0.002
    cone: str = "elliptic"
    impratio: float = 10.0
    noslip_iterations: int = 4
    object_friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    object_condim: int = 4
    pad_condim: int = 4
    pad_torsional: float = 0.005
    weld_solref: tuple[float, float] = (0.01, 1.0)


#: Default contact settings.
CONTACT = ContactSettings()


def object_hulls(obj, hulls: list[trimesh.Trimesh] | None = None) -> tuple[list, trimesh.Trimesh]:
    """Convex pieces and a visual mesh for an object, both in the object's mesh frame (metres).

    Args:
        obj: a ``trimesh.Trimesh`` (decomposed with ``sim.decompose.decompose`` when that module is
            present, else its convex hull), an object with ``.mesh`` and ``.parts[i].mesh``
            (``sim.objects.DailyObject``: one hull per part, unless decompose is present), or a list of
            convex ``trimesh.Trimesh`` hulls.
        hulls: precomputed convex hulls of ``obj`` (object frame); skips the decomposition.

    Raises:
        MeshError: empty input or a hull without volume.
    """
    if isinstance(obj, list | tuple):
        hulls = [h if h.is_convex else h.convex_hull for h in obj]
        visual = trimesh.util.concatenate(hulls) if hulls else None
    elif isinstance(obj, trimesh.Trimesh):
        visual = obj
        hulls = hulls if hulls is not None else _decompose(obj)
    elif hasattr(obj, "mesh"):
        visual = obj.mesh
        if hulls is None:
            parts = getattr(obj, "parts", None)
            hulls = _decompose(obj) if _has_decompose() or not parts else [p.mesh.convex_hull for p in parts]
    else:
        raise MeshError(
            f"cannot make a scene object from {type(obj).__name__}; accepted: trimesh.Trimesh, "
            "sim.objects.DailyObject, or a list of convex trimesh.Trimesh hulls"
        )
    if not isinstance(hulls, list | tuple) or not all(isinstance(h, trimesh.Trimesh) for h in hulls):
        raise MeshError(f"hulls must be a list of trimesh.Trimesh; got {type(hulls).__name__}")
    if not hulls:
        raise MeshError("the object has no convex hulls")
    for i, h in enumerate(hulls):
        if not np.isfinite(h.vertices).all() or h.volume <= 0.0:
            raise MeshError(f"hull {i} has no volume or non-finite vertices")
    return hulls, visual


def _has_decompose() -> bool:
    return importlib.util.find_spec("sim.decompose") is not None


def _decompose(obj) -> list[trimesh.Trimesh]:
    """CoACD hulls through ``sim.decompose`` (cached), else the convex hull (or one per part)."""
    if _has_decompose():
        return list(importlib.import_module("sim.decompose").decompose(obj))
    mesh = obj if isinstance(obj, trimesh.Trimesh) else obj.mesh
    return [mesh.convex_hull]


def _mass_properties(hulls, visual, density: float, mass: float | None):
    """Mass (kg), centre of mass (3,) and inertia (3, 3) about it, object frame."""
    body = visual if visual is not None and visual.is_volume else trimesh.util.concatenate(hulls)
    if not body.is_volume:  # overlapping hulls: use the hull of everything as the last resort
        body = body.convex_hull
    volume = float(body.volume)
    m = mass if mass is not None else density * volume
    if not m > 0.0:
        raise MeshError(f"object mass must be positive, got {m} kg")
    inertia = np.asarray(body.moment_inertia) * (m / volume)  # trimesh: unit density
    return m, np.asarray(body.center_mass, dtype=float), inertia


def _look_at(eye, target) -> np.ndarray:
    """(4,) quaternion of a camera at ``eye`` looking at ``target`` with world z up."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, look_at(eye, target)[:3, :3].ravel())
    return quat


class Scene:
    """A compiled grasp scene and its state; build with :func:`build_scene`.

    Attributes:
        model, data: the MuJoCo model and data.
        hand: the :class:`Hand`; ``binding`` its ids in ``model``.
        pose_object_rest: (7,) the object's pose on the table at reset, world frame.
        object_body: body id of the object; ``object_geoms`` (ngeom,) bool mask of its collision geoms.
        table_geom: geom id of the table.
        object_mass: kg. n_hulls: number of convex geoms of the object.
        settings: the :class:`ContactSettings` used.
    """

    def __init__(
        self, spec: mujoco.MjSpec, hand: Hand, settings: ContactSettings, rest_z: float, mass: float
    ):
        try:
            self.model = spec.compile()
        except Exception as err:
            raise SimulationError(f"the scene does not compile: {err}") from err
        self.spec = spec
        self.data = mujoco.MjData(self.model)
        self.hand = hand
        self.settings = settings
        m = self.model
        self.binding: HandBinding = hand.bind(m, _HAND_PREFIX, "hand_base")
        self.object_body = m.body("object").id
        self.object_geoms = (m.geom_bodyid == self.object_body) & (m.geom_contype != 0)
        self.n_hulls = int(self.object_geoms.sum())
        self.table_geom = m.geom("table").id
        self.object_mass = mass
        self.object_qpos = int(m.jnt_qposadr[m.joint("object_free").id])
        self.object_dof = int(m.jnt_dofadr[m.joint("object_free").id])
        self.hand_qpos = int(m.jnt_qposadr[m.joint("hand_free").id])
        self.mocap = int(m.body_mocapid[m.body("hand_target").id])
        self.hand_base_body = m.body("hand_base").id
        self.pose_object_rest = np.array([0.0, 0.0, rest_z, 1.0, 0.0, 0.0, 0.0])
        n_pads = len(hand.touch_roots)
        adr = int(m.sensor_adr[m.sensor("touch0").id])
        self.touch_slice = slice(adr, adr + 4 * n_pads)  # found, force (3) per finger in sensordata
        self._n_pads = n_pads
        self._hand_touch = int(m.sensor_adr[m.sensor("hand_object").id])  # found, force (3)
        self._on_table = int(m.sensor_adr[m.sensor("object_table").id])
        self._com_in_object = m.body_ipos[self.object_body].copy()
        self._friction0 = m.geom_friction.copy()
        self.reset()

    def reset(self, pose_hand_base: np.ndarray | None = None, ctrl: np.ndarray | None = None) -> None:
        """Restore the initial state: object at rest on the table, hand at ``pose_hand_base``, open or
        already at rest in the shape of ``ctrl``.

        Args:
            pose_hand_base: (7,) world pose of the hand base; default parked above the table.
            ctrl: the hand's actuator targets (e.g. ``hand.preshape(opening)``); default ``hand.open()``.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.geom_friction[:] = self._friction0
        d.qpos[self.object_qpos : self.object_qpos + 7] = self.pose_object_rest
        pose = pose_hand_base if pose_hand_base is not None else np.array([0, 0, _PARK_HEIGHT, 1, 0, 0, 0.0])
        self.set_hand_pose(pose, teleport=True)
        if ctrl is None or np.array_equal(ctrl, self.hand.open()):
            ctrl = self.hand.open()
        else:
            for name, qpos in self.hand.joint_state(ctrl):
                adr = int(m.jnt_qposadr[m.joint(_HAND_PREFIX + name).id])
                d.qpos[adr : adr + len(qpos)] = qpos
        self.binding.set_ctrl(d, ctrl)
        mujoco.mj_forward(m, d)

    def set_hand_pose(self, pose: np.ndarray, *, teleport: bool = False) -> None:
        """Set the mocap target of the hand base to ``pose`` (7,), world; ``teleport`` moves it too."""
        d = self.data
        d.mocap_pos[self.mocap] = pose[:3]
        d.mocap_quat[self.mocap] = pose[3:]
        if teleport:
            d.qpos[self.hand_qpos : self.hand_qpos + 7] = pose
            d.qvel[self.model.jnt_dofadr[self.model.joint("hand_free").id] :][:6] = 0.0

    def touch_forces(self) -> np.ndarray:
        """(P,) magnitude of the net contact force between each finger and the object, N.

        Read from the contact sensors, which MuJoCo evaluates inside ``mj_step`` (state before the step).
        """
        data = self.data.sensordata[self.touch_slice].reshape(self._n_pads, 4)
        return np.sqrt((data[:, 1:] ** 2).sum(axis=1))

    def hand_touches_object(self, data: mujoco.MjData | None = None) -> bool:
        """Whether any link of the hand touches the object (contact sensor, state before the last step)."""
        return bool((self.data if data is None else data).sensordata[self._hand_touch] > 0)

    def object_in_hand(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """(7,) the object in the hand base frame: its centre of mass (m) and its frame's orientation.

        From ``qpos`` (the state after the last step). The centre of mass, not the mesh origin, so
        that a turn about the object's own centre does not read as a displacement.
        """
        q = (self.data if data is None else data).qpos
        oq, hq = self.object_qpos, self.hand_qpos
        com, inv, out = np.empty(3), np.empty(4), np.empty(7)
        mujoco.mju_rotVecQuat(com, self._com_in_object, q[oq + 3 : oq + 7])
        mujoco.mju_negQuat(inv, q[hq + 3 : hq + 7])
        mujoco.mju_rotVecQuat(out[:3], com + q[oq : oq + 3] - q[hq : hq + 3], inv)
        mujoco.mju_mulQuat(out[3:], inv, q[oq + 3 : oq + 7])
        return out

    def object_com_world(self, qpos: np.ndarray) -> np.ndarray:
        """(7,) the object's centre of mass (m, world) and frame orientation, from a ``qpos`` row."""
        quat = qpos[self.object_qpos + 3 : self.object_qpos + 7]
        out = np.empty(7)
        mujoco.mju_rotVecQuat(out[:3], self._com_in_object, quat)
        out[:3] += qpos[self.object_qpos : self.object_qpos + 3]
        out[3:] = quat / np.linalg.norm(quat)
        return out

    def object_on_table(self) -> bool:
        """Whether the object touches the table (contact sensor, state before the last step)."""
        return bool(self.data.sensordata[self._on_table] > 0)

    def scale_object_friction(self, factor: float) -> None:
        """Multiply the object's friction coefficients by ``factor`` until the next :meth:`reset`."""
        self.model.geom_friction[self.object_geoms] = self._friction0[self.object_geoms] * factor

    @property
    def pose_object(self) -> np.ndarray:
        """(7,) current world pose of the object."""
        return self.data.qpos[self.object_qpos : self.object_qpos + 7].copy()

    @property
    def pose_hand_base(self) -> np.ndarray:
        """(7,) current world pose of the hand base."""
        return self.data.qpos[self.hand_qpos : self.hand_qpos + 7].copy()


def build_scene(
    obj,
    hand: str | Hand = "robotiq_2f85",
    *,
    hulls: list[trimesh.Trimesh] | None = None,
    density: float | None = None,
    mass: float | None = None,
    settings: ContactSettings = CONTACT,
    image_size: tuple[int, int] = (640, 480),
) -> Scene:
    """Build and compile the scene for one object and one hand.

    Args:
        obj: the object (see :func:`object_hulls`), in its mesh frame, metres, z up.
        hand: a hand name from ``sim.hands.HANDS`` or a :class:`Hand`.
        hulls: precomputed convex hulls of ``obj`` (skips decomposition; ``obj`` still gives the
            visual mesh and the volume).
        density: kg/m^3, used when ``mass`` is None; the volume is the mesh's (or the hulls'). None:
            the object's own ``material_density`` where it has one (a built-in container's material), else
            :data:`DEFAULT_DENSITY`.
        mass: object mass in kg (overrides ``density``).
        settings: solver and contact settings.
        image_size: (width, height) of the offscreen buffer, pixels.

    Raises:
        MeshError: the object is not usable. HandModelError: the hand model cannot be found.
        SimulationError: the scene does not compile.
    """
    hand = load_hand(hand)
    hulls, visual = object_hulls(obj, hulls)
    if density is None:
        density = getattr(obj, "material_density", None) or DEFAULT_DENSITY  # (a Trimesh's density is 1)
    m_obj, com, inertia = _mass_properties(hulls, visual, density, mass)
    spec = mujoco.MjSpec()
    spec.modelname = f"grasp_{hand.name}"
    _set_options(spec, settings)
    spec.visual.global_.offwidth, spec.visual.global_.offheight = image_size
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.55, 0.5, 0.45], rgb2=[0.6, 0.55, 0.5], width=256, height=256,
    )  # fmt: skip
    spec.add_material(name="table", textures=["", "grid"], texrepeat=[8, 8])
    world = spec.worldbody
    world.add_light(pos=[0, 0, 1.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    world.add_light(pos=[0.6, -0.6, 1.0], dir=[-0.5, 0.5, -0.7], diffuse=[0.4, 0.4, 0.4])
    world.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=_TABLE_HALF, pos=[0, 0, -_TABLE_HALF[2]],
        material="table", friction=[1.0, 0.01, 0.0001],
    )  # fmt: skip
    for name, eye in (
        ("front", [0.45, -0.45, 0.35]),
        ("side", [0.0, -0.6, 0.15]),
        ("top", [0.0, -0.05, 0.8]),
    ):
        world.add_camera(name=name, pos=eye, quat=_look_at(eye, [0.0, 0.0, 0.08]), fovy=45)
    rest_z = _add_object(spec, hulls, visual, m_obj, com, inertia, settings)
    _add_hand(spec, hand, settings)
    return Scene(spec, hand, settings, rest_z, m_obj)


def _set_options(spec: mujoco.MjSpec, s: ContactSettings) -> None:
    if s.cone not in ("elliptic", "pyramidal"):
        raise SimulationError(f"cone must be 'elliptic' or 'pyramidal', got {s.cone!r}")
    opt = spec.option
    opt.timestep = s.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if s.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.impratio = s.impratio
    opt.noslip_iterations = s.noslip_iterations


def _add_object(spec, hulls, visual, mass, com, inertia, s: ContactSettings) -> float:
    """Add the object body; returns the height of its frame above the table top, metres."""
    zmin = min(float(h.vertices[:, 2].min()) for h in hulls)
    rest_z = -zmin + _REST_GAP
    body = spec.worldbody.add_body(name="object", pos=[0, 0, rest_z])
    body.add_freejoint(name="object_free")
    body.explicitinertial = True
    body.mass = mass
    body.ipos = com
    body.fullinertia = [
        inertia[0, 0],
        inertia[1, 1],
        inertia[2, 2],
        inertia[0, 1],
        inertia[0, 2],
        inertia[1, 2],
    ]
    for i, h in enumerate(hulls):
        spec.add_mesh(name=f"hull{i}", uservert=h.vertices.ravel(), userface=h.faces.ravel())
        body.add_geom(
            name=f"hull{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"hull{i}", group=3,
            friction=s.object_friction, condim=s.object_condim, rgba=[0.3, 0.6, 0.9, 0.5],
        )  # fmt: skip
    if visual is not None:
        # Mass comes from the explicit inertial above; a shell keeps MuJoCo from refusing an open or
        # thin visual mesh for its (unused) volume.
        spec.add_mesh(
            name="object_visual", uservert=visual.vertices.ravel(), userface=visual.faces.ravel(),
            inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
        )  # fmt: skip
        body.add_geom(
            name="object_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_visual",
            contype=0, conaffinity=0, group=2, rgba=[0.85, 0.45, 0.2, 1.0],
        )  # fmt: skip
    return rest_z


def _add_hand(spec: mujoco.MjSpec, hand: Hand, s: ContactSettings) -> None:
    world = spec.worldbody
    pose0 = [0.0, 0.0, _PARK_HEIGHT]
    world.add_body(name="hand_target", mocap=True, pos=pose0)
    base = world.add_body(name="hand_base", pos=pose0, gravcomp=1.0)
    base.add_freejoint(name="hand_free")
    base.explicitinertial = True
    base.mass = 0.05
    base.inertia = [1e-5, 1e-5, 1e-5]
    child = hand.spec()
    for name in hand.pad_bodies:
        for geom in child.body(name).geoms:
            if geom.contype or geom.conaffinity:
                geom.condim = s.pad_condim
                geom.friction = [geom.friction[0], s.pad_torsional, geom.friction[2]]
    # On attach the parent's options win (with a warning when they differ): align the child's first.
    for key in ("cone", "impratio", "timestep", "integrator", "noslip_iterations"):
        setattr(child.option, key, getattr(spec.option, key))
    spec.attach(child, prefix=_HAND_PREFIX, frame=base.add_frame())
    weld = spec.add_equality(
        name="hand_drive", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1="hand_target", name2="hand_base", solref=s.weld_solref,
    )  # fmt: skip
    # All of data: anchor (3), relative pose (pos 3, quat 4), torque scale; the default offsets by 1 m.
    weld.data = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=float)
    # Touch sensing in C: one contact sensor per finger (its subtree) against the object, reporting
    # whether they touch and the net contact force; cheaper than decoding contacts in Python each step.
    for i, root in enumerate(hand.touch_roots):
        spec.add_sensor(
            name=f"touch{i}", type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=_HAND_PREFIX + root,
            reftype=mujoco.mjtObj.mjOBJ_BODY, refname="object",
            intprm=[_CONTACT_FOUND_FORCE, _CONTACT_NETFORCE, 1],
        )  # fmt: skip
    spec.add_sensor(
        name="hand_object", type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_XBODY, objname="hand_base",
        reftype=mujoco.mjtObj.mjOBJ_BODY, refname="object",
        intprm=[_CONTACT_FOUND_FORCE, _CONTACT_NETFORCE, 1],
    )  # fmt: skip
    spec.add_sensor(
        name="object_table", type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_BODY, objname="object", reftype=mujoco.mjtObj.mjOBJ_GEOM, refname="table",
        intprm=[1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND), 0, 1],
    )  # fmt: skip
