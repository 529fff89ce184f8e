"""Benchmark of fitting.render: soft silhouette forward / forward+backward and hard rasteriser.

Meshes are synthetic quadruped-like "creatures" (ellipsoid body, head, four legs, tail; separate
closed parts that overlap in the image) with about 7,800 faces (SMAL size) and 14,000 faces
(SMPL size), seen from a three-quarter view so that legs and head occlude the body outline.

Usage:  PYTHONPATH=. python bench/bench_render.py [--threads N] [--repeats R]
Prints a table and appends it to bench/results/render.txt.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from fitting.render import rasterize_hard, silhouette_iou_loss, soft_silhouette


def _part_meshes(n: int) -> list[trimesh.Trimesh]:
    """Creature parts in the body frame (metres, +Y up, facing +Z); resolution grows with n."""
    parts = []
    body = trimesh.creation.uv_sphere(1.0, count=[2 * n, 3 * n])
    body.apply_scale([0.25, 0.22, 0.5])
    body.apply_translation([0.0, 0.55, 0.0])
    parts.append(body)
    head = trimesh.creation.uv_sphere(0.15, count=[n, 2 * n])
    head.apply_translation([0.0, 0.8, 0.55])
    parts.append(head)
    for sx in (-1, 1):
        for sz in (-1, 1):
            leg = trimesh.creation.capsule(0.45, 0.06, count=[n, 2 * n])  # along Z
            leg.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
            leg.apply_translation([0.15 * sx, 0.3, 0.32 * sz])
            parts.append(leg)
    tail = trimesh.creation.capsule(0.35, 0.03, count=[max(n // 2, 3), n])
    tail.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 0, 0]))
    tail.apply_translation([0.0, 0.75, -0.6])
    parts.append(tail)
    return parts


def make_creature(target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float vertices (body frame, metres) and (F, 3) faces with F close to target."""
    best = None
    for n in range(3, 200):
        mesh = trimesh.util.concatenate(_part_meshes(n))
        err = abs(len(mesh.faces) - target_faces)
        if best is None or err < abs(len(best.faces) - target_faces):
            best = mesh
        if len(mesh.faces) > target_faces:
            break
    return np.asarray(best.vertices, dtype=np.float64), np.asarray(best.faces, dtype=np.int64)


def view_creature(
    verts: np.ndarray, image_px: int, batch: int, jitter: float = 0.0, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project creature vertices into a (image_px x image_px) image for ``batch`` cameras.

    Returns verts_px (B, V, 2) pixels and depth (B, V) metres (camera frame: +Z forward, y down).
    """
    rng = np.random.default_rng(seed)
    out_px, out_z = [], []
    for _ in range(batch):
        yaw = math.radians(60.0) + jitter * rng.standard_normal()
        pitch = math.radians(15.0)
        rot = trimesh.transformations.euler_matrix(pitch, yaw, 0.0, "sxyz")[:3, :3]
        vc = verts @ rot.T
        vc = vc * np.array([1.0, -1.0, 1.0]) + np.array([0.0, 0.45, 3.0])  # image y down
        focal = 2.2 * image_px
        px = focal * vc[:, :2] / vc[:, 2:3] + image_px / 2.0
        out_px.append(px)
        out_z.append(vc[:, 2])
    return (
        torch.tensor(np.stack(out_px), dtype=torch.float32),
        torch.tensor(np.stack(out_z), dtype=torch.float32),
    )


def _time(fn, repeats: int) -> tuple[float, float]:
    """Median wall-clock and median process CPU time of ``fn()`` in milliseconds."""
    fn()  # warm-up (also fills the topology cache)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--sigma", type=float, default=1.0)
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        f"# {datetime.datetime.now().isoformat(timespec='seconds')}  torch {torch.__version__}  "
        f"cpus {os.cpu_count()}  load(1 min) {load:.2f}  {platform.processor() or ''}",
        f"# sigma {args.sigma} px, band 4 sigma, median of {args.repeats}; ms per call for the "
        "whole batch, wall-clock (process CPU time in brackets); hard = rasterize_hard z-buffer",
        f"{'thr':>3} {'faces':>6} {'verts':>6} {'px':>4} {'B':>2} {'fwd':>15} {'fwd+bwd':>15} "
        f"{'hard':>15} {'band px/img':>11} {'IoU(soft,hard)':>14}",
    ]
    print("\n".join(lines), flush=True)
    for threads in args.threads:
        torch.set_num_threads(threads)
        lines += _run(args, threads)
    out = Path(__file__).resolve().parent / "results" / "render.txt"
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("a") as fh:
        fh.write("\n".join(lines) + "\n\n")


def _run(args: argparse.Namespace, threads: int) -> list[str]:
    lines = []
    for target in (7800, 14000):
        verts, faces_np = make_creature(target)
        faces = torch.from_numpy(faces_np)
        for size in (128, 256):
            for batch in (1, 8):
                vpx, z = view_creature(verts, size, batch, jitter=0.1)
                target_mask = (rasterize_hard(vpx, z, faces, (size, size))[0] >= 0).float()

                def fwd(vpx=vpx, size=size, faces=faces):
                    with torch.no_grad():
                        return soft_silhouette(vpx, faces, (size, size), sigma=args.sigma)

                def fwd_bwd(vpx=vpx, size=size, target_mask=target_mask, faces=faces):
                    v = vpx.clone().requires_grad_(True)
                    s = soft_silhouette(v, faces, (size, size), sigma=args.sigma)
                    silhouette_iou_loss(s, target_mask).sum().backward()
                    return v.grad

                def hard(vpx=vpx, z=z, size=size, faces=faces):
                    return rasterize_hard(vpx, z, faces, (size, size))

                t_f = _time(fwd, args.repeats)
                t_fb = _time(fwd_bwd, args.repeats)
                t_h = _time(hard, args.repeats)
                soft = fwd()
                band = ((soft > 0) & (soft < 1)).sum().item() / batch
                iou = float(1 - silhouette_iou_loss(soft, target_mask).mean())
                cells = " ".join(f"{w:>7.1f} ({c:>5.1f})" for w, c in (t_f, t_fb, t_h))
                line = (
                    f"{threads:>3} {len(faces_np):>6} {len(verts):>6} {size:>4} {batch:>2} "
                    f"{cells} {band:>11.0f} {iou:>14.4f}"
                )
                print(line, flush=True)
                lines.append(line)
    return lines


if __name__ == "__main__":
    main()
