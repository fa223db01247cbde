"""What the 3D view draws, and the pure geometry behind it.

The pure functions (:func:`nozzle_centerline`, :func:`tube_vertices`, :func:`height_field_mesh`,
:func:`trail_segments`, ...) turn beam coordinates and poses into points; :class:`ToolScene` owns the
Viser scene nodes, creates them once and then only assigns their properties in place (20-170 us per
assignment against ~0.6 ms to re-add a node), one :meth:`ToolScene.draw` per tick.

Scene tree: ``/world`` (axes) -> ``/world/tcp`` (the TCP/flange frame, moved live) ->
``/world/tcp/nozzle`` (the nozzle frame, fixed by the tool mount: x along the undeformed tool axis)
holding the ghost (undeformed) and the deflected nozzle, both tubes in nozzle coordinates. The
contact trail and the arrows live in world coordinates. Colours follow the paper's Fig. 8:
estimated normal red, reference normal blue.

Cost per frame in a browser without a GPU (software WebGL, where the page applies the viewer's
updates once per drawn frame, so the frame time bounds the update rate): it grows with the pixels a
node fills and with the instances of an instanced node, far less with its triangles. So the trail
is a point cloud (one plain draw) rather than line segments (one instance per segment, drawn twice
for their antialiased edge), the holder a tube mesh sharing the nozzle's material, the straight
ghost two rings, and the reference surface, which fills most of the canvas in the follow view, and
the frames are off at start (:attr:`SceneConfig.hidden_items`). ``benchmarks/viewer.py --render-costs`` measures
each item.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser
from scipy.spatial.transform import Rotation

from flexserve.estimation.surfaces import Surface
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.viewer.config import DISPLAY_ITEM_NAMES, SceneConfig, SurfaceConfig

ESTIMATED_NORMAL_RGB = (220, 30, 30)
REFERENCE_NORMAL_RGB = (30, 80, 230)
FORCE_RGB = (20, 160, 60)
NOZZLE_RGB = (235, 150, 30)
GHOST_RGB = (150, 150, 150)
HOLDER_RGB = (110, 110, 120)
TRAIL_RGB = (200, 30, 160)
BACKGROUND_RGB = (255, 255, 255)
SURFACE_RGB = (170, 200, 225)
TUBE_SIDES = 12
#: label in the legend and on its toggle, and colour, of every name in DISPLAY_ITEM_NAMES
_LEGEND = {
    "nozzle": ("Nozzle, deflected (orange)", NOZZLE_RGB),
    "ghost": ("Nozzle, undeformed (grey, faint)", GHOST_RGB),
    "holder": ("Holder TCP → nozzle root (dark grey)", HOLDER_RGB),
    "contact": ("Contact point and trail (magenta)", TRAIL_RGB),
    "estimated_normal": ("Estimated normal (red)", ESTIMATED_NORMAL_RGB),
    "reference_normal": ("Reference normal (blue)", REFERENCE_NORMAL_RGB),
    "contact_force": ("Contact force on the tool (green)", FORCE_RGB),
    "surface": ("Reference surface (light blue)", SURFACE_RGB),
    "frames": ("Frames: world, TCP (x red, y green, z blue)", (200, 60, 60)),
}
#: the display list: (name, label in the legend and its toggle, colour), one entry per drawn item
DISPLAY_ITEMS = tuple((name, *_LEGEND[name]) for name in DISPLAY_ITEM_NAMES)
#: length of the drawn reference normal relative to the estimated one (see ToolScene)
REFERENCE_ARROW_SCALE = 1.3
#: ambient light intensity when the environment map is off (three.js units)
AMBIENT_INTENSITY = 1.2
#: the follow camera keeps at least this angle between its line of sight and the nozzle axis, so the
#: tool never stands between the camera and the normals drawn at its tip [rad]
FOLLOW_MIN_ANGLE_TO_TOOL_RAD = np.deg2rad(50.0)
#: the surface mesh is drawn this much below its true height, so that the contact trail and frames
#: lying on it stay visible instead of fighting it in the depth buffer (far below what the eye resolves
#: next to the 0.8 mm nozzle)
SURFACE_DRAW_OFFSET_M = 2e-4
#: geometry is re-sent to the browsers only when it moved more than this: far below a pixel at the
#: follow camera's distance, so nothing visible is lost, while a still tool costs no geometry update
#: (each one makes a software-WebGL browser rebuild and re-upload the buffers) [m]
GEOMETRY_TOLERANCE_M = 5e-6
#: the contact trail (up to ``trail_length`` points) is re-sent at most this often [Hz]: it grows
#: by a fraction of a millimetre per tick, and its geometry is the largest one updated while running
TRAIL_RATE_HZ = 10.0
#: diameter of a trail point relative to the nozzle radius: dots a tick apart read as a line
TRAIL_POINT_SIZE_PER_RADIUS = 0.75
#: radius of the holder's tube relative to the nozzle length (thicker than the nozzle, thinner
#: than the arrow heads)
HOLDER_RADIUS_PER_LENGTH = 1.0 / 30.0
#: icosphere subdivisions of the contact marker (2: 320 triangles, round at any zoom it is seen at)
CONTACT_MARKER_SUBDIVISIONS = 2

# 3-point Gauss-Legendre rule on [-1, 1]: exact for polynomials up to degree 5, here w'(x)^2 (degree 4
# on each cubic Hermite element), so u(x) below is exact, not a numerical approximation.
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(3)


def beam_model_for(length_m: float, n_dof: int) -> BeamModel:
    """A beam with the estimate's discretisation (2N DOFs); only L and N enter the shape functions."""
    if n_dof < 2 or n_dof % 2:
        raise ValueError(f"beam coordinates: {n_dof} DOFs per plane, expected an even number >= 2")
    return BeamModel(BeamParameters(length_m=length_m, n_elements=n_dof // 2))


def _shortening_quadrature(model: BeamModel, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gauss nodes (n_stations, n_elements, 3) [m] and weights of the same shape for u(x) below."""
    x_m = np.asarray(x_m, dtype=float)
    edges = np.arange(model.params.n_elements + 1) * model.element_length_m
    lower = np.minimum(x_m[:, None], edges[None, :-1])  # (n_stations, n_elements)
    upper = np.minimum(x_m[:, None], edges[None, 1:])
    half = 0.5 * (upper - lower)
    nodes = 0.5 * (upper + lower)[..., None] + half[..., None] * _GAUSS_NODES
    return nodes, 0.5 * half[..., None] * _GAUSS_WEIGHTS


def axial_shortening(model: BeamModel, q_y: np.ndarray, q_z: np.ndarray, x_m: np.ndarray) -> np.ndarray:
    """u(x) = 1/2 int_0^x (w_y'^2 + w_z'^2) ds at stations ``x_m`` (1-D) [m] (eq. 26 up to x).

    At x = L it equals :meth:`BeamModel.foreshortening` (q^T U_L q / 2), so the drawn tip is the
    model's tip e_r (eq. 22/25). Integrated per element with 3-point Gauss, exact for Hermite cubics.
    """
    nodes, weights = _shortening_quadrature(model, x_m)
    slope_sq = model.slope(q_y, nodes) ** 2 + model.slope(q_z, nodes) ** 2
    return np.sum(weights * slope_sq, axis=(-2, -1))


class CenterlineMap:
    """The drawn centre line at fixed stations as linear maps of the beam coordinates q.

    w(x) and w'(x) are linear in q, so their values at the ``n_stations`` stations and at the Gauss
    nodes of u(x) (:func:`axial_shortening`) are matrices built once per beam model and station
    count; each tick is then a few small products instead of evaluating the shape functions again.
    """

    def __init__(self, model: BeamModel, n_stations: int) -> None:
        self.x_m = np.linspace(0.0, model.length_m, n_stations)
        basis = np.eye(model.n_dof)  # w(x) for each unit coordinate: the columns of the map
        self._deflection = np.stack([model.deflection(e, self.x_m) for e in basis], axis=-1)  # (n_stations, 2N)
        nodes, weights = _shortening_quadrature(model, self.x_m)
        self._slope = np.stack([model.slope(e, nodes).reshape(-1) for e in basis], axis=-1)  # (nodes, 2N)
        self._weights = weights.reshape(n_stations, -1)  # per station, over its own nodes

    def __call__(self, q_y: np.ndarray, q_z: np.ndarray, exaggeration: float = 1.0) -> np.ndarray:
        """Deflected centre line in the nozzle frame, (n_stations, 3) [m], root first, tip last.

        Point at station x: (x - u(x), k w_y(x), k w_z(x)) with the exaggeration k on the transverse
        deflection only; the axial shortening u(x) stays true. k = 1 puts the last point on e_r.
        """
        q = np.column_stack([q_y, q_z])  # (2N, 2)
        slope_sq = np.square(self._slope @ q).sum(axis=1).reshape(self._weights.shape)
        shortening = np.sum(self._weights * slope_sq, axis=1)
        w = self._deflection @ q
        return np.column_stack([self.x_m - shortening, exaggeration * w[:, 0], exaggeration * w[:, 1]])


def nozzle_centerline(
    model: BeamModel, q_y: np.ndarray, q_z: np.ndarray, n_stations: int, exaggeration: float = 1.0
) -> np.ndarray:
    """Deflected centre line in the nozzle frame, (n_stations, 3) [m]: :class:`CenterlineMap` once."""
    return CenterlineMap(model, n_stations)(q_y, q_z, exaggeration)


def tube_vertices(centerline: np.ndarray, radius_m: float, n_sides: int = TUBE_SIDES) -> np.ndarray:
    """Rings of ``n_sides`` vertices around each centre-line point, perpendicular to the tangent.

    Returns (n_stations * n_sides, 3). The ring axes are a reference axis made orthogonal to the
    local tangent and their cross product, so the tube keeps its radius when it bends; the reference
    is the frame's z axis, or its x axis for a tube running mostly along z (the holder).
    """
    tangent = np.gradient(centerline, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    along = centerline[-1] - centerline[0]
    ez = np.array([0.0, 0.0, 1.0])
    if abs(along @ ez) > np.cos(np.deg2rad(30.0)) * np.linalg.norm(along):
        ez = np.array([1.0, 0.0, 0.0])
    first = ez - (tangent @ ez)[:, None] * tangent
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(tangent, first)
    angle = 2.0 * np.pi * np.arange(n_sides) / n_sides
    ring = np.cos(angle)[None, :, None] * first[:, None, :] + np.sin(angle)[None, :, None] * second[:, None, :]
    return (centerline[:, None, :] + radius_m * ring).reshape(-1, 3)


def tube_faces(n_stations: int, n_sides: int = TUBE_SIDES) -> np.ndarray:
    """Triangles (2 (n_stations - 1) n_sides, 3) joining consecutive rings of :func:`tube_vertices`."""
    station = np.arange(n_stations - 1)[:, None]
    side = np.arange(n_sides)[None, :]
    a = station * n_sides + side
    b = station * n_sides + (side + 1) % n_sides
    c, d = a + n_sides, b + n_sides
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])


def height_field_mesh(
    surface: Surface, x_range_m: tuple[float, float], y_range_m: tuple[float, float], resolution: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (resolution^2, 3) on z = surface.height(x, y) and triangles over the grid."""
    x, y = np.meshgrid(np.linspace(*x_range_m, resolution), np.linspace(*y_range_m, resolution), indexing="ij")
    vertices = np.stack([x, y, surface.height(x, y)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(resolution - 1), np.arange(resolution - 1), indexing="ij")
    a = (i * resolution + j).ravel()
    b, c, d = a + resolution, a + 1, a + resolution + 1
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([c, b, d], -1)])
    return vertices, faces


def surface_mesh(surface: SurfaceConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """The configured surface as (vertices, faces) over its drawn extent, or None for "none".

    A plane is exact with its four corners (two triangles); only a curved surface needs the
    ``resolution`` grid. Thousands of tiny triangles cost a browser without a GPU far more per frame
    than two large ones covering the same pixels.
    """
    built = surface.build()
    if built is None:
        return None
    return height_field_mesh(built, *surface.extent_m(), 2 if surface.kind == "plane" else surface.resolution)


def trail_colors(n_points: int) -> np.ndarray:
    """Colours (n_points, 3) uint8 of a trail held oldest first: fading from the background
    (oldest) to :data:`TRAIL_RGB` (newest)."""
    weight = np.linspace(0.0, 1.0, n_points)[:, None]
    colors = (1.0 - weight) * np.array(BACKGROUND_RGB) + weight * np.array(TRAIL_RGB)
    return np.round(colors).astype(np.uint8)


def straight_tube(start_m: np.ndarray, end_m: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A straight tube (vertices, faces) from ``start_m`` to ``end_m``: two rings suffice."""
    line = np.stack([np.asarray(start_m, dtype=float), np.asarray(end_m, dtype=float)])
    return tube_vertices(line, radius_m), tube_faces(2)


def moved_beyond(sent_m: np.ndarray, now_m: np.ndarray, tolerance_m: float) -> bool:
    """Whether points ``now_m`` differ from the ``sent_m`` ones (same shape, else: yes) by more
    than ``tolerance_m`` anywhere: the test for re-sending geometry to the browsers."""
    sent_m, now_m = np.asarray(sent_m, dtype=float), np.asarray(now_m, dtype=float)
    if sent_m.shape != now_m.shape:
        return True
    return bool(np.max(np.abs(sent_m - now_m), initial=0.0) > tolerance_m)


def arrow(origin_m: np.ndarray, vector_m: np.ndarray) -> np.ndarray:
    """One arrow for ``add_arrows``: start/end points, shape (1, 2, 3)."""
    origin_m = np.asarray(origin_m, dtype=float)
    return np.stack([origin_m, origin_m + np.asarray(vector_m, dtype=float)])[None]


def wxyz_z_to(direction: np.ndarray) -> np.ndarray:
    """Scalar-first quaternion of the smallest rotation taking +z onto ``direction`` (non-zero).

    Half-angle form q ~ (1 + z.d, z x d) (z = +z, d unit), exact and cheap enough for every tick;
    the antiparallel case is a half turn about x.
    """
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    quaternion = np.array([1.0 + d[2], -d[1], d[0], 0.0])
    norm = np.linalg.norm(quaternion)
    return quaternion / norm if norm > 1e-9 else np.array([0.0, 1.0, 0.0, 0.0])


def wxyz_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Viser's scalar-first quaternion of a rotation matrix."""
    return Rotation.from_matrix(rotation).as_quat(scalar_first=True)


def away_from_axis(direction: np.ndarray, axis: np.ndarray, min_angle_rad: float) -> np.ndarray:
    """``direction`` (unit) turned in the plane it spans with ``axis`` until the angle between them
    is at least ``min_angle_rad`` (unchanged if it already is; a direction along the axis is turned
    towards world x). Keeps the follow camera from looking down the tool onto the normals."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    direction = np.asarray(direction, dtype=float)
    along = float(direction @ axis)
    if along <= np.cos(min_angle_rad):
        return direction
    across = direction - along * axis
    if np.linalg.norm(across) < 1e-9:
        across = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    across /= np.linalg.norm(across)
    return np.cos(min_angle_rad) * axis + np.sin(min_angle_rad) * across


@dataclass(frozen=True)
class SceneFrame:
    """Everything one tick draws, in SI units (world frame unless the name says otherwise).

    tcp_position_m / R_world_tcp: TCP pose; q: (2, 2N) beam coordinates of planes [y, z];
    contact_point_m: estimated contact point (the estimated tip when not in contact), where the
    arrows start; in_contact: whether it joins the trail; normals are unit vectors; contact_force_N
    is the force on the tool at the tip. Optional fields are None when the daemon has not published them.
    """

    tcp_position_m: np.ndarray
    R_world_tcp: np.ndarray
    q: np.ndarray | None = None
    contact_point_m: np.ndarray | None = None
    in_contact: bool = False
    estimated_normal: np.ndarray | None = None
    reference_normal: np.ndarray | None = None
    contact_force_N: np.ndarray | None = None


class ToolScene:
    """The scene nodes of one viewer, created once and updated in place by :meth:`draw`."""

    def __init__(self, server: viser.ViserServer, config: SceneConfig, mount: ToolMount, surface: SurfaceConfig):
        self._config = config
        self._scene = server.scene
        self._trail = np.zeros((0, 3))
        self._trail_sent_s = -np.inf  # when the trail geometry was last sent (monotonic clock) [s]
        self._trail_changed = False  # points added since then
        self._sent_nozzle = np.zeros((0, 3))  # the centre line of the drawn nozzle [m]
        self._centerlines: dict[int, CenterlineMap] = {}
        self._shown = {name: name not in config.hidden_items for name in DISPLAY_ITEM_NAMES}
        self._R_tcp_nozzle = np.eye(3)
        scene = server.scene
        scene.set_up_direction("+z")
        scene.configure_default_lights(cast_shadow=False)  # nothing here needs shadows; they cost a pass per frame
        if not config.environment_map:
            scene.configure_environment_map(None)
            # without image-based lighting the default lights alone leave the colours dark: an
            # ambient light keeps every item's colour recognisable against the legend (no extra pass)
            scene.add_light_ambient("/lights/ambient", intensity=AMBIENT_INTENSITY)
        length = config.nozzle_length_m
        frames = self._shown["frames"]
        self.world = scene.add_frame("/world", show_axes=frames, axes_length=3 * length, axes_radius=length / 120)
        self.tcp = scene.add_frame("/world/tcp", show_axes=frames, axes_length=2 * length, axes_radius=length / 60)
        self.nozzle = scene.add_frame("/world/tcp/nozzle", show_axes=False)
        # the rigid holder (TCP -> sensor -> nozzle root), so the nozzle visibly hangs on the flange
        self.holder = scene.add_mesh_simple("/world/tcp/holder", *straight_tube(np.zeros(3), np.eye(3)[0], 1.0),
                                            color=HOLDER_RGB, cast_shadow=False, visible=self._shown["holder"])
        self.set_mount(mount)
        # the undeformed nozzle is straight: two rings (the deflected one needs every station)
        ghost = straight_tube(np.zeros(3), np.array([length, 0.0, 0.0]), config.nozzle_radius_m)
        self.ghost = scene.add_mesh_simple("/world/tcp/nozzle/ghost", *ghost, color=GHOST_RGB, opacity=0.25,
                                           cast_shadow=False, visible=self._shown["ghost"])
        rest = np.zeros(2)
        straight = nozzle_centerline(beam_model_for(length, 2), rest, rest, config.n_stations)
        self.deflected = scene.add_mesh_simple(
            "/world/tcp/nozzle/deflected", tube_vertices(straight, config.nozzle_radius_m),
            tube_faces(config.n_stations), color=NOZZLE_RGB, cast_shadow=False, visible=self._shown["nozzle"])
        # with exaggeration != 1 the drawn tip is not where the tool is: it is labelled as drawn
        self.exaggerated_tip = scene.add_label("/world/tcp/nozzle/exaggerated_tip", "", visible=False,
                                               font_screen_scale=0.8, anchor="center-left")
        self.contact = scene.add_icosphere("/world/contact", radius=config.nozzle_radius_m * 1.5, color=TRAIL_RGB,
                                           subdivisions=CONTACT_MARKER_SUBDIVISIONS, cast_shadow=False, visible=False)
        self.trail = scene.add_point_cloud(  # float32: float16 positions are ~1 mm coarse a metre out
            "/world/trail", np.zeros((1, 3)), trail_colors(1),
            point_size=TRAIL_POINT_SIZE_PER_RADIUS * config.nozzle_radius_m, point_shape="circle",
            point_shading="flat", precision="float32", visible=False)
        # Arrows are unit arrows along their node's z, aimed by the node pose and sized by its scale, so
        # that each tick changes poses only (geometry updates reach the browser later than poses).
        unit = arrow(np.zeros(3), np.array([0.0, 0.0, 1.0]))
        # heads wider than the nozzle and the holder: a normal along the tool (pressing straight down)
        # still shows its head beside the tool from any follow-camera direction
        arrow_size = {"shaft_radius": length / 50, "head_radius": length / 12, "head_length": length / 6}
        self.estimated_normal = scene.add_arrows(
            "/world/estimated_normal", config.normal_arrow_m * unit, ESTIMATED_NORMAL_RGB, **arrow_size, visible=False)
        # the reference normal is drawn longer and thinner: where the estimate agrees with it (the usual
        # case), its head still stands out above the estimated one instead of vanishing inside it
        self.reference_normal = scene.add_arrows(
            "/world/reference_normal", REFERENCE_ARROW_SCALE * config.normal_arrow_m * unit, REFERENCE_NORMAL_RGB,
            shaft_radius=0.6 * arrow_size["shaft_radius"], head_radius=0.8 * arrow_size["head_radius"],
            head_length=arrow_size["head_length"], visible=False)
        self.contact_force = scene.add_arrows("/world/contact_force", unit, FORCE_RGB, **arrow_size, visible=False)
        self.surface: viser.MeshHandle | None = None
        self.show_surface(surface_mesh(surface))
        server.initial_camera.position = (0.10, -0.12, 0.12)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)
        server.initial_camera.near = 1e-3

    def set_mount(self, mount: ToolMount) -> None:
        """Hang the nozzle on the TCP where ``mount`` puts it (the daemon's mount, once it is known)."""
        self.nozzle.position = mount.r_tcp_nozzle_m
        self.nozzle.wxyz = wxyz_from_matrix(mount.R_tcp_nozzle)
        self._R_tcp_nozzle = np.asarray(mount.R_tcp_nozzle, dtype=float)
        radius = HOLDER_RADIUS_PER_LENGTH * self._config.nozzle_length_m
        self.holder.vertices = straight_tube(np.zeros(3), mount.r_tcp_nozzle_m, radius)[0].astype(np.float32)

    def show_surface(self, mesh: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Draw this surface mesh (vertices, faces) instead of the current one (None: no surface).

        Rare (at start and when the daemon reports its reference surface), so the node is re-added.
        Toon shading: a large surface in PBR shading costs browsers without a GPU several times the
        frame time of everything else.
        """
        if self.surface is not None:
            self.surface.remove()
            self.surface = None
        if mesh is not None:
            self.surface = self._scene.add_mesh_simple(
                "/world/surface", *mesh, color=SURFACE_RGB, side="double", cast_shadow=False, material="toon3",
                position=(0.0, 0.0, -SURFACE_DRAW_OFFSET_M), visible=self._shown["surface"],
            )

    def set_shown(self, name: str, shown: bool) -> None:
        """Show or hide one item of :data:`DISPLAY_ITEMS` (the per-tick draw respects it)."""
        if name not in self._shown:
            raise ValueError(f"display item {name!r}: must be one of {', '.join(self._shown)}")
        self._shown[name] = shown
        self._trail_changed |= name == "contact" and shown  # re-send the trail once shown again
        static = {"nozzle": (self.deflected,), "ghost": (self.ghost,), "holder": (self.holder,),
                  "surface": (self.surface,) if self.surface is not None else (),
                  "frames": (self.world, self.tcp)}
        for handle in static.get(name, ()):
            if name == "frames":
                handle.show_axes = shown
            else:
                handle.visible = shown
        if not shown:
            for handle in {"contact": (self.contact, self.trail), "estimated_normal": (self.estimated_normal,),
                           "reference_normal": (self.reference_normal,),
                           "contact_force": (self.contact_force,)}.get(name, ()):
                handle.visible = False

    def centerline(self, n_dof: int) -> CenterlineMap:
        """The centre-line map for the estimate's 2N DOFs (built once per discretisation)."""
        if n_dof not in self._centerlines:
            model = beam_model_for(self._config.nozzle_length_m, n_dof)
            self._centerlines[n_dof] = CenterlineMap(model, self._config.n_stations)
        return self._centerlines[n_dof]

    def clear_trail(self) -> None:
        self._trail = np.zeros((0, 3))
        self._trail_changed = False
        self.trail.visible = False

    def draw(self, frame: SceneFrame, exaggeration: float, now_s: float) -> None:
        """Move the frames and reshape the nozzle, trail and arrows for one tick (call in atomic()).

        Poses are sent every tick; geometry only when it changed by more than
        ``GEOMETRY_TOLERANCE_M``, the trail at most at ``TRAIL_RATE_HZ`` (``now_s``: a monotonic
        clock [s]). Non-finite values (an invalid estimate, a broken pose) leave the previous
        geometry in place.
        """
        config = self._config
        if np.all(np.isfinite(frame.tcp_position_m)) and np.all(np.isfinite(frame.R_world_tcp)):
            self.tcp.position = frame.tcp_position_m
            self.tcp.wxyz = wxyz_from_matrix(frame.R_world_tcp)
        if frame.q is not None and np.all(np.isfinite(frame.q)):
            q = np.asarray(frame.q, dtype=float)
            centerline = self.centerline(q.shape[-1])(q[0], q[1], exaggeration)
            if moved_beyond(self._sent_nozzle, centerline, GEOMETRY_TOLERANCE_M):
                self.deflected.vertices = tube_vertices(centerline, config.nozzle_radius_m).astype(np.float32)
                self._sent_nozzle = centerline
            self._label_tip(centerline[-1], exaggeration)
        point = frame.contact_point_m
        self.contact.visible = point is not None and self._shown["contact"]
        if point is None:
            for handle in (self.estimated_normal, self.reference_normal, self.contact_force):
                handle.visible = False
            return
        self.contact.position = point
        point = np.asarray(point, dtype=float)
        if frame.in_contact and (not len(self._trail) or moved_beyond(self._trail[-1], point, GEOMETRY_TOLERANCE_M)):
            self._trail = np.concatenate([self._trail, point[None]])[-config.trail_length:]
            self._trail_changed = True
        due = now_s - self._trail_sent_s >= 1.0 / TRAIL_RATE_HZ
        if self._trail_changed and due and len(self._trail) >= 2 and self._shown["contact"]:
            self.trail.points, self.trail.colors = self._trail.astype(np.float32), trail_colors(len(self._trail))
            self.trail.visible = True
            self._trail_sent_s, self._trail_changed = now_s, False
        self._aim(self.estimated_normal, point, frame.estimated_normal if self._shown["estimated_normal"] else None)
        self._aim(self.reference_normal, point, frame.reference_normal if self._shown["reference_normal"] else None)
        force = frame.contact_force_N if self._shown["contact_force"] else None
        if self._aim(self.contact_force, point, force):
            length = config.force_arrow_m_per_N * float(np.linalg.norm(force))
            self.contact_force.scale = (1.0, 1.0, length)  # along the arrow only: the shaft keeps its radius

    def _label_tip(self, tip_nozzle_m: np.ndarray, exaggeration: float) -> None:
        """Mark the drawn tip as exaggerated (the contact marker stays at the estimated point)."""
        exaggerated = exaggeration != 1.0 and self._shown["nozzle"]
        if exaggerated:
            self.exaggerated_tip.position = tip_nozzle_m
            text = f"drawn tip, deflection ×{exaggeration:g}"
            if self.exaggerated_tip.text != text:
                self.exaggerated_tip.text = text
        if self.exaggerated_tip.visible != exaggerated:
            self.exaggerated_tip.visible = exaggerated

    @staticmethod
    def _aim(handle: viser.ArrowsHandle, origin: np.ndarray, direction: np.ndarray | None) -> bool:
        """Put the arrow node at ``origin`` with its z along ``direction``; hide it if there is none."""
        if direction is None or not np.all(np.isfinite(direction)) or not np.any(direction):
            handle.visible = False
            return False
        handle.position = origin
        handle.wxyz = wxyz_z_to(direction)
        handle.visible = True
        return True

    def follow(self, clients: Callable[[], dict[int, viser.ClientHandle]], frame: SceneFrame) -> None:
        """Follow-the-tool camera: each client's camera looks at the contact point (else the TCP)
        from ``camera_distance_m``, along the viewing direction the user orbits to.

        ``clients`` returns the connected clients (``ViserServer.get_clients``); it is asked again
        before each client is moved, so a browser that closed meanwhile is skipped rather than sent
        a message it will never read. The distance is re-imposed every tick rather than kept from the
        client's reported camera: the browser echoes its camera with a delay, and an echo of the old
        pose would undo the move.
        """
        target = frame.contact_point_m if frame.contact_point_m is not None else frame.tcp_position_m
        target = np.asarray(target, dtype=float)
        if not np.all(np.isfinite(target)):
            return
        tool_axis = frame.R_world_tcp @ self._R_tcp_nozzle @ np.array([-1.0, 0.0, 0.0])  # tip -> root, world
        for client_id, client in clients().items():
            if client_id not in clients():  # disconnected since the first look
                continue
            camera = client.camera
            offset = np.asarray(camera.position) - np.asarray(camera.look_at)
            norm = np.linalg.norm(offset)
            direction = offset / norm if norm > 0 else np.array([0.6, -0.6, 0.5]) / np.linalg.norm([0.6, -0.6, 0.5])
            direction = away_from_axis(direction, tool_axis, FOLLOW_MIN_ANGLE_TO_TOOL_RAD)
            with client.atomic():  # position first: setting it shifts look_at along (viser CameraHandle)
                camera.position = target + self._config.camera_distance_m * direction
                camera.look_at = target
