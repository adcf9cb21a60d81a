import numpy as np
import pytest

from cbfocus.graph.builder import CameraFrame, FocusError, FocusObject, GraphBuilder
from cbfocus.graph.render import overlay_png, topdown_png
from cbfocus.graph.scene_graph import FrameMeta, Role
from cbfocus.perception.segment import ColorSegmenter, OracleSegmenter, SegmentationError
from cbfocus.relations.base import GripperState
from cbfocus.relations.geometric import GeometricRelations
from tests.helpers import look_at_camera, render_boxes

BOXES = [
    (2, [-0.12, -0.12, 0.0], [0.12, 0.12, 0.002], (30, 200, 30)),      # green pad (flat)
    (3, [-0.02, -0.02, 0.002], [0.02, 0.02, 0.042], (220, 20, 20)),    # red cube, on the pad
    (4, [0.15, 0.10, 0.0], [0.19, 0.14, 0.04], (20, 30, 220)),         # blue cube, elsewhere
]
ID_MAP = {1: "table", 2: "green_pad", 3: "red_cube", 4: "blue_cube"}


def frames(size=96):
    out = []
    for eye in ([0.45, 0.05, 0.45], [-0.35, -0.3, 0.5]):
        cam = look_at_camera(eye, size=size)
        d, seg, rgb = render_boxes(cam, BOXES, size=size)
        out.append(CameraFrame(d, cam, rgb, {"segmentation": seg, "id_to_name": ID_MAP}))
    return out


def test_focused_graph_from_rgbd(tmp_path):
    b = GraphBuilder(OracleSegmenter(), GeometricRelations(), points_per_node=64)
    tcp = np.eye(4)
    tcp[:3, 3] = [0.0, 0.0, 0.2]
    res = b.build(frames(), [FocusObject("red cube", Role.OBJECT), FocusObject("green pad", Role.TARGET)],
                  gripper=GripperState([0, 0, 0.2], 0.08, False), tcp_pose=tcp, robot_state=np.zeros(9),
                  meta=FrameMeta("ep", 0, "place the red cube onto the green pad"))
    g = res.graph
    assert g.names == ["gripper", "red cube", "green pad"]  # focus: the blue cube is left out
    assert all(len(n.points) == 64 for n in g.nodes)
    cube = g.node("red cube").points
    assert np.all(np.abs(cube[:, :2]) < 0.021) and cube[:, 2].max() < 0.043
    assert g.has("red cube", "on", "green pad")
    assert g.node("red cube").mask_area > 0
    assert np.allclose(g.node("gripper").centroid[:2], 0, atol=0.02)
    png = overlay_png(g, frames()[0].rgb, frames()[0].camera, res.masks[0])
    td = topdown_png(g)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and td[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "overlay.png").write_bytes(png)
    import cv2
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (96 * 4, 96 * 4, 3)


def test_colour_segmentation_path_and_errors():
    b = GraphBuilder(ColorSegmenter(), GeometricRelations(), points_per_node=32)
    fr = [CameraFrame(f.depth, f.camera, f.rgb) for f in frames()]
    tcp = np.eye(4)
    tcp[:3, 3] = [0.1, 0.0, 0.3]
    g = b.build(fr, [FocusObject("blue cube"), FocusObject("red cube")], tcp_pose=tcp, robot_state=np.zeros(9)).graph
    c = g.node("blue cube").centroid
    assert 0.15 < c[0] < 0.19 and 0.10 < c[1] < 0.14
    with pytest.raises(FocusError, match="not visible"):
        b.build(fr, [FocusObject("purple cube")], tcp_pose=tcp)
    with pytest.raises(SegmentationError, match="unknown object name"):
        GraphBuilder(OracleSegmenter(), GeometricRelations()).build(frames(), [FocusObject("lamp")], tcp_pose=tcp)
    with pytest.raises(FocusError, match="reserved"):
        b.build(fr, [FocusObject("gripper")], tcp_pose=tcp)


def test_gripper_points_from_hand_link_segmentation():
    hand = (9, [-0.03, -0.01, 0.15], [0.03, 0.01, 0.19], (200, 200, 200))
    ids = {**ID_MAP, 9: "panda_hand"}
    fr = []
    for eye in ([0.45, 0.05, 0.45], [-0.35, -0.3, 0.5]):
        cam = look_at_camera(eye, size=96)
        d, seg, rgb = render_boxes(cam, BOXES + [hand], size=96)
        fr.append(CameraFrame(d, cam, rgb, {"segmentation": seg, "id_to_name": ids}))
    far_pose = np.eye(4)
    far_pose[:3, 3] = [1.0, 1.0, 1.0]  # the model fallback would put the gripper here
    res = GraphBuilder(OracleSegmenter(), GeometricRelations(), points_per_node=32).build(
        fr, [FocusObject("red cube")], tcp_pose=far_pose)
    gp = res.graph.node("gripper").points
    assert np.all(gp[:, 2] > 0.149) and np.all(np.abs(gp[:, 0]) < 0.031)
    assert res.masks[0]["gripper"].any()


def test_node_memory_carries_a_hidden_object():
    """The red cube vanishes from every camera (under the hand): without memory the build fails;
    with it the node keeps its last points, moved with the hand while grasped, until max_age."""
    from cbfocus.graph.builder import NodeMemory

    b = GraphBuilder(OracleSegmenter(), GeometricRelations(), points_per_node=32)
    objs = [FocusObject("red cube", Role.OBJECT), FocusObject("green pad", Role.TARGET)]
    tcp = np.eye(4)
    tcp[:3, 3] = [0.0, 0.0, 0.02]                      # fingers around the cube, closing on it
    grip = GripperState([0, 0, 0.02], 0.04, True)
    mem = NodeMemory(max_age=2)
    g0 = b.build(frames(), objs, gripper=grip, tcp_pose=tcp, robot_state=np.zeros(9), memory=mem).graph
    assert g0.has("gripper", "grasping", "red cube")
    hidden = [CameraFrame(f.depth, f.camera, f.rgb, {"segmentation": np.where(f.extras["segmentation"] == 3, 1,
                                                                             f.extras["segmentation"]),
                                                       "id_to_name": ID_MAP}) for f in frames()]
    with pytest.raises(FocusError, match="red cube"):
        b.build(hidden, objs, gripper=grip, tcp_pose=tcp, robot_state=np.zeros(9))
    up = tcp.copy()
    up[:3, 3] += [0.05, 0.0, 0.1]                      # the hand lifted and moved the cube
    g1 = b.build(hidden, objs, gripper=grip, tcp_pose=up, robot_state=np.zeros(9), memory=mem).graph
    n1 = g1.node("red cube")
    assert n1.mask_area == 0 and g1.node("green pad").mask_area > 0
    assert np.allclose(n1.centroid - g0.node("red cube").centroid, [0.05, 0.0, 0.1], atol=1e-5)
    b.build(hidden, objs, gripper=grip, tcp_pose=up, robot_state=np.zeros(9), memory=mem)
    with pytest.raises(FocusError, match="red cube"):           # unseen for max_age frames: given up
        b.build(hidden, objs, gripper=grip, tcp_pose=up, robot_state=np.zeros(9), memory=mem)
