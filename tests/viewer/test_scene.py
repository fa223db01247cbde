"""Pure geometry of the viewer's scene, checked against the beam model and independent integrals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid
from scipy.spatial.transform import Rotation

from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface
from flexserve.model import ToolMount
from flexserve.viewer.scene import (
    BACKGROUND_RGB,
    CenterlineMap,
    TUBE_SIDES,
    SURFACE_DRAW_OFFSET_M,
    TRAIL_RGB,
    DISPLAY_ITEMS,
    away_from_axis,
    axial_shortening,
    beam_model_for,
    height_field_mesh,
    nozzle_centerline,
    straight_tube,
    trail_colors,
    tube_faces,
    tube_vertices,
    wxyz_from_matrix,
    wxyz_z_to,
)

pytestmark = pytest.mark.unit

LENGTH_M = 0.015


def _static_shape(model, force_y_N: float, force_z_N: float) -> tuple[np.ndarray, np.ndarray]:
    return model.static_deflection(force_y_N), model.static_deflection(force_z_N)


@pytest.mark.parametrize("n_elements", [1, 3])
def test_drawn_tip_is_the_estimated_tip(n_elements: int) -> None:
    model = beam_model_for(LENGTH_M, 2 * n_elements)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q_y, q_z = _static_shape(model, *rng.uniform(-3.0, 3.0, 2))
        q_y = q_y + rng.normal(0.0, 1e-5, q_y.shape)  # not only static shapes
        line = nozzle_centerline(model, q_y, q_z, n_stations=17)
        np.testing.assert_allclose(line[-1], model.tip_position(q_y, q_z), rtol=0, atol=1e-15)
        np.testing.assert_allclose(line[0], 0.0, atol=1e-18)


@pytest.mark.parametrize("n_elements", [1, 2, 5])
def test_centerline_map_equals_the_shape_functions_at_each_station(n_elements: int) -> None:
    model = beam_model_for(LENGTH_M, 2 * n_elements)
    line_of = CenterlineMap(model, 13)
    x = np.linspace(0.0, LENGTH_M, 13)
    rng = np.random.default_rng(n_elements)
    for _ in range(5):
        q_y, q_z = rng.normal(0.0, 1e-3, (2, model.n_dof))
        expected = np.column_stack([x - axial_shortening(model, q_y, q_z, x), 2.5 * model.deflection(q_y, x),
                                    2.5 * model.deflection(q_z, x)])
        np.testing.assert_allclose(line_of(q_y, q_z, 2.5), expected, rtol=1e-12, atol=1e-12 * LENGTH_M)


def test_axial_shortening_matches_a_fine_numerical_integral() -> None:
    model = beam_model_for(LENGTH_M, 6)
    q_y, q_z = _static_shape(model, 2.0, -1.0)
    fine = np.linspace(0.0, LENGTH_M, 20001)
    slope_sq = model.slope(q_y, fine) ** 2 + model.slope(q_z, fine) ** 2
    reference = 0.5 * cumulative_trapezoid(slope_sq, fine, initial=0.0)
    stations = fine[::1000]
    np.testing.assert_allclose(axial_shortening(model, q_y, q_z, stations), reference[::1000], rtol=1e-6, atol=1e-15)
    # and its end point is the model's u(L) = q^T U_L q / 2 (eq. 26)
    np.testing.assert_allclose(axial_shortening(model, q_y, q_z, np.array([LENGTH_M]))[0],
                               model.foreshortening(q_y, q_z), rtol=1e-12)


def test_exaggeration_scales_the_transverse_deflection_only() -> None:
    model = beam_model_for(LENGTH_M, 4)
    q_y, q_z = _static_shape(model, 1.5, 0.7)
    true = nozzle_centerline(model, q_y, q_z, 11, exaggeration=1.0)
    for k in (0.0, 3.0, 20.0):
        drawn = nozzle_centerline(model, q_y, q_z, 11, exaggeration=k)
        np.testing.assert_allclose(drawn[:, 1:], k * true[:, 1:], rtol=1e-13, atol=1e-20)
        np.testing.assert_array_equal(drawn[:, 0], true[:, 0])
    # the ghost (q = 0) is the straight undeformed nozzle along x
    rest = np.zeros(model.n_dof)
    ghost = nozzle_centerline(model, rest, rest, 11, exaggeration=20.0)
    np.testing.assert_allclose(ghost, np.stack([np.linspace(0, LENGTH_M, 11), np.zeros(11), np.zeros(11)], -1))
    # the tip deflection of a 1 N push is the cantilever's L^3 / (3 EI) along y
    np.testing.assert_allclose(true[-1, 1], model.tip_compliance() * 1.5, rtol=1e-12)


def test_tube_rings_have_the_radius_and_are_perpendicular_to_the_tangent() -> None:
    model = beam_model_for(LENGTH_M, 4)
    q_y, q_z = _static_shape(model, 20.0, 10.0)  # a visibly bent tube
    line = nozzle_centerline(model, q_y, q_z, 9)
    radius = 8e-4
    rings = tube_vertices(line, radius, n_sides=10).reshape(9, 10, 3) - line[:, None, :]
    np.testing.assert_allclose(np.linalg.norm(rings, axis=-1), radius, rtol=1e-12)
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("sij,sj->si", rings, tangent), 0.0, atol=1e-15)
    faces = tube_faces(9, 10)
    assert faces.shape == (2 * 8 * 10, 3)
    assert faces.min() == 0 and faces.max() == 9 * 10 - 1
    assert len({tuple(sorted(f)) for f in faces}) == len(faces)  # no duplicated triangle


def test_world_pose_of_the_drawn_tip_is_the_contact_point() -> None:
    """The scene tree world <- TCP <- nozzle puts the drawn tip where p_tcp + R (r + R_n e_r) is."""
    model = beam_model_for(LENGTH_M, 2)
    mount = ToolMount()
    q_y, q_z = _static_shape(model, 1.0, -2.0)
    rotation = Rotation.from_rotvec([0.3, -2.8, 0.4])
    tcp = np.array([0.4, -0.1, 0.25])
    tip_nozzle = nozzle_centerline(model, q_y, q_z, 8)[-1]
    # compose the scene-node poses the way the browser does (quaternions from wxyz_from_matrix)
    r_world_tcp = Rotation.from_quat(wxyz_from_matrix(rotation.as_matrix()), scalar_first=True)
    r_tcp_nozzle = Rotation.from_quat(wxyz_from_matrix(mount.R_tcp_nozzle), scalar_first=True)
    drawn = tcp + r_world_tcp.apply(mount.r_tcp_nozzle_m + r_tcp_nozzle.apply(tip_nozzle))
    expected = tcp + rotation.as_matrix() @ (mount.r_tcp_nozzle_m + mount.R_tcp_nozzle @ model.tip_position(q_y, q_z))
    np.testing.assert_allclose(drawn, expected, atol=1e-15)


@pytest.mark.parametrize(
    "surface", [PlaneSurface.tilted(20.0, point_m=(0.01, 0.0, 0.02)), MembraneSurface(MembraneConfig(scale_z_m=0.02))]
)
def test_height_field_mesh_lies_on_the_surface(surface) -> None:
    vertices, faces = height_field_mesh(surface, (-0.05, 0.05), (-0.04, 0.05), 21)
    assert vertices.shape == (21 * 21, 3) and faces.shape == (2 * 20 * 20, 3)
    np.testing.assert_allclose(surface.height_above(vertices), 0.0, atol=1e-15)
    assert faces.min() == 0 and faces.max() == 21 * 21 - 1
    # every triangle faces up (counter-clockwise seen from +z): the surface is lit from above
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)


def test_trail_fades_from_background_to_the_trail_colour() -> None:
    colors = trail_colors(6)
    assert colors.shape == (6, 3) and colors.dtype == np.uint8
    np.testing.assert_array_equal(colors[0], BACKGROUND_RGB)
    np.testing.assert_array_equal(colors[-1], TRAIL_RGB)
    distance_to_trail = np.abs(colors.astype(int) - TRAIL_RGB).sum(axis=1)
    assert np.all(np.diff(distance_to_trail) < 0)  # newer points are closer to the trail colour


@pytest.mark.parametrize("end", [(0.0, 0.0, 0.05), (0.03, -0.01, 0.0), (0.001, 0.0, -0.04)])
def test_a_straight_tube_has_its_radius_around_its_axis(end) -> None:
    """Along z (the holder) as well as across it: every vertex at the radius from the axis, two rings."""
    start, end = np.array([0.01, 0.02, 0.0]), np.asarray(end)
    vertices, faces = straight_tube(start, end, 5e-4)
    assert vertices.shape == (2 * TUBE_SIDES, 3) and faces.shape == (2 * TUBE_SIDES, 3) and faces.max() == len(vertices) - 1
    axis = (end - start) / np.linalg.norm(end - start)
    offset = vertices - start
    radial = offset - (offset @ axis)[:, None] * axis
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), 5e-4, rtol=1e-9)
    np.testing.assert_allclose(offset[:TUBE_SIDES] @ axis, 0.0, atol=1e-15)  # the first ring at the start
    np.testing.assert_allclose(offset[TUBE_SIDES:] @ axis, np.linalg.norm(end - start), rtol=1e-12)


def test_arrow_orientation_takes_z_onto_the_direction() -> None:
    rng = np.random.default_rng(8)
    directions = list(rng.normal(size=(20, 3))) + [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -2.0])]
    for direction in directions:
        rotation = Rotation.from_quat(wxyz_z_to(direction), scalar_first=True)
        np.testing.assert_allclose(rotation.apply([0.0, 0.0, 1.0]), direction / np.linalg.norm(direction), atol=1e-12)


def test_tool_scene_nodes_hold_the_drawn_geometry() -> None:
    """ToolScene on a real (browserless) Viser server: node properties after draw() are the geometry."""
    import viser

    from flexserve.viewer.config import SceneConfig, SurfaceConfig
    from flexserve.viewer.scene import SceneFrame, ToolScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        config = SceneConfig(trail_length=3, force_arrow_m_per_N=0.01)
        surface = SurfaceConfig(kind="membrane", resolution=15)
        mount = ToolMount()
        scene = ToolScene(server, config, mount, surface)
        membrane = surface.build()
        np.testing.assert_allclose(membrane.height_above(scene.surface.vertices.astype(float)), 0.0, atol=1e-7)
        np.testing.assert_allclose(scene.surface.position, (0.0, 0.0, -SURFACE_DRAW_OFFSET_M))
        np.testing.assert_allclose(scene.nozzle.position, mount.r_tcp_nozzle_m)
        model = beam_model_for(config.nozzle_length_m, 4)
        q = np.stack(_static_shape(model, 1.0, -0.5))
        rotation = Rotation.from_rotvec([np.pi, 0.1, 0.0]).as_matrix()
        normal, force = np.array([0.0, 0.2, 1.0]), np.array([0.3, 0.0, 2.0])
        points = [np.array([0.01 * i, 0.0, 0.0]) for i in range(4)]
        for k, point in enumerate(points):
            scene.draw(SceneFrame(tcp_position_m=np.array([0.0, 0.0, 0.1]), R_world_tcp=rotation, q=q,
                                  contact_point_m=point, in_contact=True, estimated_normal=normal, reference_normal=None,
                                  contact_force_N=force), exaggeration=2.0, now_s=float(k))
        line = nozzle_centerline(model, q[0], q[1], config.n_stations, exaggeration=2.0)
        np.testing.assert_allclose(scene.deflected.vertices, tube_vertices(line, config.nozzle_radius_m), atol=1e-9)
        np.testing.assert_allclose(scene.tcp.wxyz, wxyz_from_matrix(rotation))
        for handle in (scene.contact, scene.estimated_normal, scene.contact_force):
            np.testing.assert_allclose(handle.position, points[-1])
        assert not scene.reference_normal.visible and scene.estimated_normal.visible
        aimed = Rotation.from_quat(scene.estimated_normal.wxyz, scalar_first=True).apply([0.0, 0.0, 1.0])
        np.testing.assert_allclose(aimed, normal / np.linalg.norm(normal), atol=1e-12)
        assert scene.contact_force.scale == pytest.approx((1.0, 1.0, 0.01 * np.linalg.norm(force)))
        # the trail keeps the newest trail_length contact points, oldest first, fading in
        np.testing.assert_allclose(scene.trail.points, np.stack(points[-3:]), atol=1e-7)
        np.testing.assert_array_equal(scene.trail.colors, trail_colors(3))
        # the holder runs from the TCP to the nozzle root, around the mount's offset
        holder_axis = mount.r_tcp_nozzle_m / np.linalg.norm(mount.r_tcp_nozzle_m)
        np.testing.assert_allclose(scene.holder.vertices[TUBE_SIDES:] @ holder_axis, np.linalg.norm(mount.r_tcp_nozzle_m),
                                   rtol=1e-6)
        # the reference surface and the frames are off at start (SceneConfig.hidden_items), then
        # shown by their toggles
        assert not scene.surface.visible and not scene.world.show_axes and not scene.tcp.show_axes
        scene.set_shown("surface", True)
        scene.set_shown("frames", True)
        assert scene.surface.visible and scene.world.show_axes and scene.tcp.show_axes
        # exaggeration 2: the drawn tip is labelled where it is drawn, in nozzle coordinates
        assert scene.exaggerated_tip.visible and "×2" in scene.exaggerated_tip.text
        np.testing.assert_allclose(scene.exaggerated_tip.position, line[-1])
        # the display list: a hidden item stays hidden through the next draws, and comes back
        scene.set_shown("estimated_normal", False)
        scene.set_shown("surface", False)
        scene.draw(SceneFrame(tcp_position_m=np.array([0.0, 0.0, 0.1]), R_world_tcp=rotation, q=q, contact_point_m=points[0],
                              in_contact=True, estimated_normal=normal, contact_force_N=force), exaggeration=1.0, now_s=10.0)
        assert not scene.estimated_normal.visible and not scene.surface.visible and scene.contact_force.visible
        assert not scene.exaggerated_tip.visible  # true scale: nothing to mark
        scene.set_shown("estimated_normal", True)
        scene.draw(SceneFrame(tcp_position_m=np.array([0.0, 0.0, 0.1]), R_world_tcp=rotation, q=q, contact_point_m=points[0],
                              in_contact=True, estimated_normal=normal, contact_force_N=force), exaggeration=1.0, now_s=11.0)
        assert scene.estimated_normal.visible
        with pytest.raises(ValueError, match="display item 'spline'"):
            scene.set_shown("spline", True)
    finally:
        server.stop()


def test_the_display_list_names_each_item_once_with_its_colour() -> None:
    names = [name for name, _label, _rgb in DISPLAY_ITEMS]
    assert len(set(names)) == len(names) and {"nozzle", "estimated_normal", "reference_normal", "contact"} <= set(names)
    assert all("(" in label for _name, label, _rgb in DISPLAY_ITEMS)  # the colour is named in words


@pytest.mark.parametrize("view", [(0.0, 0.0, 1.0), (0.1, 0.0, 1.0), (0.7, 0.0, 0.7), (1.0, 0.0, 0.0)])
def test_the_follow_camera_never_looks_down_the_tool(view: tuple[float, float, float]) -> None:
    axis = np.array([0.0, 0.0, 1.0])  # tip -> root: the tool stands above the contact point
    direction = np.asarray(view) / np.linalg.norm(view)
    turned = away_from_axis(direction, axis, np.deg2rad(50.0))
    assert np.linalg.norm(turned) == pytest.approx(1.0)
    assert np.degrees(np.arccos(turned @ axis)) >= 50.0 - 1e-9
    if np.degrees(np.arccos(direction @ axis)) >= 50.0:
        np.testing.assert_allclose(turned, direction)  # already clear of the tool: unchanged


def test_non_finite_input_keeps_the_previous_geometry() -> None:
    import viser

    from flexserve.viewer.config import SceneConfig, SurfaceConfig
    from flexserve.viewer.scene import SceneFrame, ToolScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ToolScene(server, SceneConfig(), ToolMount(), SurfaceConfig())
        model = beam_model_for(LENGTH_M, 2)
        q = np.stack(_static_shape(model, 1.0, 0.0))
        good = SceneFrame(tcp_position_m=np.array([0.1, 0.0, 0.2]), R_world_tcp=np.eye(3), q=q)
        scene.draw(good, 1.0, now_s=0.0)
        vertices, position = scene.deflected.vertices.copy(), scene.tcp.position
        bad = SceneFrame(tcp_position_m=np.full(3, np.nan), R_world_tcp=np.eye(3), q=np.full_like(q, np.nan))
        scene.draw(bad, 1.0, now_s=1.0)
        np.testing.assert_array_equal(scene.deflected.vertices, vertices)
        np.testing.assert_array_equal(scene.tcp.position, position)
        assert not scene.contact.visible and not scene.estimated_normal.visible
    finally:
        server.stop()


def test_only_contact_points_join_the_trail() -> None:
    import viser

    from flexserve.viewer.config import SceneConfig, SurfaceConfig
    from flexserve.viewer.scene import SceneFrame, ToolScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ToolScene(server, SceneConfig(), ToolMount(), SurfaceConfig())
        for i, in_contact in enumerate([True, True, False, True]):
            scene.draw(SceneFrame(tcp_position_m=np.zeros(3), R_world_tcp=np.eye(3), contact_point_m=np.array([i, 0.0, 0.0]),
                                  in_contact=in_contact), 1.0, now_s=float(i))
        np.testing.assert_array_equal(scene.trail.points[:, 0], [0, 1, 3])
        np.testing.assert_array_equal(scene.contact.position, [3.0, 0.0, 0.0])
    finally:
        server.stop()


def test_geometry_is_resent_only_when_it_moved_and_the_trail_at_its_own_rate() -> None:
    import viser

    from flexserve.viewer.config import SceneConfig, SurfaceConfig
    from flexserve.viewer.scene import GEOMETRY_TOLERANCE_M, TRAIL_RATE_HZ, SceneFrame, ToolScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ToolScene(server, SceneConfig(), ToolMount(), SurfaceConfig())
        model = beam_model_for(LENGTH_M, 2)
        q = np.stack(_static_shape(model, 1.0, 0.0))
        period = 1.0 / TRAIL_RATE_HZ

        def draw(x_m: float, now_s: float, q: np.ndarray = q) -> None:
            scene.draw(SceneFrame(tcp_position_m=np.zeros(3), R_world_tcp=np.eye(3), q=q,
                                  contact_point_m=np.array([x_m, 0.0, 0.0]), in_contact=True), 1.0, now_s=now_s)

        draw(0.0, 0.0)
        draw(0.001, 0.1 * period)  # the first two points: sent at once
        assert scene.trail.points.shape[0] == 2
        sent = scene.deflected.vertices.copy()
        scene.deflected.vertices = np.zeros_like(sent)  # a marker: is the nozzle re-sent?
        draw(0.002, 0.2 * period, q * (1.0 + 1e-3 * GEOMETRY_TOLERANCE_M / np.abs(q).max()))  # far below the tolerance
        assert scene.trail.points.shape[0] == 2  # a new point, but the trail is not due yet
        assert not np.any(scene.deflected.vertices)  # sub-tolerance change: nothing re-sent
        draw(0.002 + 0.1 * GEOMETRY_TOLERANCE_M, 1.3 * period, 2.0 * q)  # the same contact point, a new shape
        assert scene.trail.points.shape[0] == 3  # due: the point of the last tick, not a duplicate
        np.testing.assert_array_equal(scene.deflected.vertices.shape, sent.shape)
        assert np.any(scene.deflected.vertices)
    finally:
        server.stop()


def test_scene_frame_takes_a_decoded_robot_states_read_only_pose():
    """The viewer draws the TCP from a decoded RobotState batch, whose arrays are read-only views."""
    from flexserve.bus.schema import RobotState, decode, encode
    from flexserve.viewer.app import scene_frame

    pose = np.array([[0.45, 0.0, 0.2, np.pi, 0.0, 0.0], [0.46, 0.01, 0.2, 0.0, np.pi / 2, 0.0]])
    state = decode(encode(RobotState(robot_id="ur5e", stamp_ns=1, controller_timestamp_s=[0.0, 0.002], host_receive_ns=[1, 2],
                                     sample_stamp_ns=[1, 2], tcp_pose_base=pose, tcp_speed_base=np.zeros((2, 6)),
                                     robot_mode=[7, 7], safety_mode=[1, 1], runtime_state=[2, 2])))
    assert not state.tcp_pose_base.flags.writeable
    frame = scene_frame(None, state.tcp_pose_base[-1], None)
    np.testing.assert_allclose(frame.tcp_position_m, pose[-1, :3])
    np.testing.assert_allclose(frame.R_world_tcp, Rotation.from_rotvec(pose[-1, 3:]).as_matrix(), atol=1e-12)


class _Camera:
    def __init__(self) -> None:
        self.position, self.look_at = (0.1, 0.0, 0.1), (0.0, 0.0, 0.0)


class _Client:
    """What ToolScene.follow touches of a viser ClientHandle: its camera and atomic()."""

    def __init__(self) -> None:
        self.camera = _Camera()

    def atomic(self):
        import contextlib
        return contextlib.nullcontext()


def test_the_follow_camera_skips_a_client_that_disconnected_meanwhile() -> None:
    import viser

    from flexserve.viewer.config import SceneConfig, SurfaceConfig
    from flexserve.viewer.scene import SceneFrame, ToolScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        config = SceneConfig()
        scene = ToolScene(server, config, ToolMount(), SurfaceConfig())
        staying, leaving = _Client(), _Client()
        answers = iter([{1: staying, 2: leaving}] + [{1: staying}] * 3)  # 2 closes after the first look
        target = np.array([0.01, 0.02, 0.0])
        scene.follow(lambda: next(answers), SceneFrame(tcp_position_m=np.zeros(3), R_world_tcp=np.eye(3),
                                                       contact_point_m=target))
        assert leaving.camera.position == (0.1, 0.0, 0.1)  # untouched: no message for a closed page
        np.testing.assert_allclose(staying.camera.look_at, target)
        assert np.linalg.norm(np.asarray(staying.camera.position) - target) == pytest.approx(config.camera_distance_m)
    finally:
        server.stop()
