"""Documentation pictures of the built-in human (``docs/human_*.png``): orthographic renders
of a model file's shapes, joints, keypoints and a few poses. numpy + OpenCV only."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bodymodels.human_gen.build import height
from bodymodels.human_gen.rig import fk
from bodymodels.skeletons import SMPL_JOINT_NAMES, SMPL_PARENTS

__all__ = ["DOC_POSES", "VIEWS", "pose_model", "render", "render_docs"]

VIEWS = {
    "front": np.eye(3),  # viewer on +Z looking at the face, subject's left on the image right
    "side": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),  # from the right
}


def render(
    verts: np.ndarray,
    faces: np.ndarray,
    view: str,
    size: tuple[int, int],
    window: tuple[np.ndarray, np.ndarray],
    color=(214, 178, 152),
) -> np.ndarray:
    """Orthographic render (painter's algorithm, depth-sorted faces, Lambert shading).

    Args:
        verts: (V,3) body frame. faces: (F,3) outward triangles.
        view: key of ``VIEWS``. size: (width, height) pixels.
        window: ((x0, y0), (x1, y1)) image-plane rectangle in metres, kept fixed across panels.

    Returns:
        (H,W,3) uint8 RGB image.
    """
    import cv2

    q = verts @ VIEWS[view].T
    w, h = size
    lo, hi = np.asarray(window[0]), np.asarray(window[1])
    scale = min(w / (hi[0] - lo[0]), h / (hi[1] - lo[1]))
    centre = (lo + hi) / 2
    px = np.stack([(q[:, 0] - centre[0]) * scale + w / 2, h / 2 - (q[:, 1] - centre[1]) * scale], 1)
    tri = q[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])
    shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    img = np.full((h, w, 3), 255, np.uint8)
    for fi in np.argsort(tri[:, :, 2].mean(1)):  # far to near
        if n[fi, 2] <= 0:
            continue
        col = tuple(int(c * shade[fi]) for c in color)
        cv2.fillConvexPoly(img, np.round(px[faces[fi]] * 4).astype(np.int32), col, cv2.LINE_AA, 2)
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    return out


def _axis_angle(aa: np.ndarray) -> np.ndarray:
    """(J,3) axis-angle -> (J,3,3) rotation matrices (Rodrigues)."""
    out = np.tile(np.eye(3), (len(aa), 1, 1))
    for i, r in enumerate(aa):
        ang = np.linalg.norm(r)
        if ang > 1e-12:
            x, y, zz = r / ang
            k = np.array([[0.0, -zz, y], [zz, 0.0, -x], [-y, x, 0.0]])
            out[i] = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)
    return out


def pose_model(z, betas: np.ndarray, pose: dict[str, tuple[float, float, float]]) -> np.ndarray:
    """Vertices (V,3) of a model file posed by ``{joint name: axis-angle}`` (plain LBS)."""
    v = z["v_template"].astype(np.float64) + z["shapedirs"].astype(np.float64) @ betas
    j = z["J_regressor"].astype(np.float64) @ v
    aa = np.zeros((24, 3))
    for name, r in pose.items():
        aa[SMPL_JOINT_NAMES.index(name)] = r
    world, posed = fk(_axis_angle(aa), j[None])
    t = posed[0] - np.einsum("jab,jb->ja", world, j)
    w = z["weights"].astype(np.float64)
    return np.einsum("vab,vb->va", np.einsum("vj,jab->vab", w, world), v) + w @ t


DOC_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "A-pose": {"left_shoulder": (0, 0, -1.1), "right_shoulder": (0, 0, 1.1)},
    "walk": {"left_hip": (-0.45, 0, 0), "right_hip": (0.3, 0, 0), "right_knee": (0.6, 0, 0),
             "left_shoulder": (0.3, 0, -1.2), "right_shoulder": (-0.3, 0, 1.2),
             "left_elbow": (0, -0.5, 0), "right_elbow": (0, 0.9, 0)},
    "reach": {"spine2": (0.2, 0, 0.1), "left_shoulder": (0, 0, 0.9), "left_elbow": (0, -0.3, 0),
              "right_shoulder": (0, 0.3, 1.3), "right_elbow": (0, 1.5, 0), "neck": (0, 0.4, 0),
              "left_knee": (0.3, 0, 0), "right_hip": (0, 0, 0.25)},
}  # fmt: skip


def render_docs(model_path: Path, out_dir: Path) -> list[Path]:
    """``human_shapes.png`` (mean and ±2σ of the first three components, front and side),
    ``human_joints.png`` (SMPL joints in red, COCO-17 keypoints in blue on the mean body) and
    ``human_poses.png`` (the mean body and ±2σ of the first component, posed by LBS)."""
    import cv2

    z = np.load(model_path, allow_pickle=False)
    tmpl, sd, faces = z["v_template"], z["shapedirs"], z["faces"]
    jreg = z["J_regressor"]
    out_dir.mkdir(parents=True, exist_ok=True)
    bodies = {(k, s): tmpl + s * sd[:, :, k] for k in range(3) for s in (-2.0, 0.0, 2.0)}
    allv = np.concatenate(list(bodies.values()))
    lo, hi = allv.min(0) - 0.03, allv.max(0) + 0.03
    front = ((lo[0], lo[1]), (hi[0], hi[1]))
    side = ((lo[2] - 0.1, lo[1]), (hi[2] + 0.1, hi[1]))
    fw = int(round(400 * (hi[0] - lo[0]) / (hi[1] - lo[1])))
    sw = int(round(400 * (hi[2] - lo[2] + 0.2) / (hi[1] - lo[1])))
    rows = []
    for k in range(3):
        row = []
        for s in (-2.0, 0.0, 2.0):
            v = bodies[(k, s)]
            tag = "mean" if s == 0 else f"beta{k + 1} {s:+.0f}"
            tag += f"  {height(v):.2f} m"
            row.append(_label(render(v, faces, "front", (fw, 400), front), tag))
            row.append(render(v, faces, "side", (sw, 400), side))
            row.append(np.full((400, 8, 3), 255, np.uint8))
        rows.append(np.concatenate(row, 1))
    shapes = np.concatenate(rows, 0)
    paths = [out_dir / "human_shapes.png"]
    cv2.imwrite(str(paths[0]), shapes[..., ::-1])
    # joints and keypoints
    panels = []
    joints = jreg @ tmpl
    jw, vw = z["kp_coco17_joint_weights"], z["kp_coco17_vertex_weights"]
    kps = jw @ joints + vw @ tmpl
    front = ((-0.9, -0.92), (0.9, 0.82))
    side = ((-0.4, -0.92), (0.4, 0.82))
    for view, win, size in (("front", front, (580, 560)), ("side", side, (260, 560))):
        img = render(tmpl, faces, view, size, win, color=(225, 215, 205))
        lo, hi = np.asarray(win[0]), np.asarray(win[1])
        scale = min(size[0] / (hi[0] - lo[0]), size[1] / (hi[1] - lo[1]))
        c = (lo + hi) / 2

        def to_px(p, v=view, sc=scale, cc=c, sz=size):
            q = p @ VIEWS[v].T
            return (int((q[0] - cc[0]) * sc + sz[0] / 2), int(sz[1] / 2 - (q[1] - cc[1]) * sc))

        for j, p in enumerate(SMPL_PARENTS):
            if p >= 0:
                cv2.line(img, to_px(joints[j]), to_px(joints[p]), (200, 60, 60), 1, cv2.LINE_AA)
        for p in joints:
            cv2.circle(img, to_px(p), 3, (220, 30, 30), -1, cv2.LINE_AA)
        for p in kps:
            cv2.circle(img, to_px(p), 3, (30, 60, 220), -1, cv2.LINE_AA)
        panels.append(img)
    paths.append(out_dir / "human_joints.png")
    cv2.imwrite(str(paths[1]), np.concatenate(panels, 1)[..., ::-1])
    # posed bodies
    rows = []
    win_f, win_s = ((-1.0, -1.0), (1.0, 1.45)), ((-0.8, -1.0), (0.8, 1.45))
    for s in (-2.0, 0.0, 2.0):
        betas = np.zeros(sd.shape[-1])
        betas[0] = s
        row = []
        for name, pose in DOC_POSES.items():
            v = pose_model(z, betas, pose)
            tag = f"{name}, beta1 {s:+.0f}" if s else f"{name}, mean"
            row.append(_label(render(v, faces, "front", (300, 368), win_f), tag))
            row.append(render(v, faces, "side", (240, 368), win_s))
        rows.append(np.concatenate(row, 1))
    paths.append(out_dir / "human_poses.png")
    cv2.imwrite(str(paths[2]), np.concatenate(rows, 0)[..., ::-1])
    return paths
