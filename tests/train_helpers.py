"""A tiny correspondence dataset for the training tests, written straight into shards.

Skips the slow stages (ACE mapping, generation): each synthetic scene is a slanted surface in front
of cameras at random poses; a frame's scene coordinates are the exact world points seen at the ACE
cell centres, so pose and coordinates are consistent as a perfect head would produce them. Variants
are the same camera rotated in-plane (``pose @ Rz``, as the generator's augmentation) with part of the
map masked, like a padded crop.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa

from marepo.geometry import cell_centres_uv, make_K, make_pose, rotation_z_33
from pipelines.store import manifest, shards

MAP_H, MAP_W = 6, 8
K_33 = make_K(40.0, 40.0, 32.0, 24.0)  # an image of 64 x 48 pixels -> 8 x 6 ACE cells


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A camera looking roughly along world +z, with random yaw and a little pitch and roll."""
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    R_x = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    R_z = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return R_y @ R_x @ R_z


def _frame(rng: np.random.Generator, pose_c2w_44: np.ndarray, scene_tilt: np.ndarray) -> np.ndarray:
    """World points ``(3, H, W)`` at the cell centres of a camera at ``pose_c2w_44``."""
    uv = cell_centres_uv(MAP_H, MAP_W)
    rays = np.concatenate([uv, np.ones((MAP_H, MAP_W, 1))], axis=-1) @ np.linalg.inv(K_33).T
    depth = 4.0 + scene_tilt[0] * rays[..., 0] + scene_tilt[1] * rays[..., 1] + rng.normal(0, 0.01, (MAP_H, MAP_W))
    X_c = rays * depth[..., None]
    X_w = X_c @ pose_c2w_44[:3, :3].T + pose_c2w_44[:3, 3]
    return X_w.transpose(2, 0, 1)


def scene_rows(scene: str, n_frames: int, n_variants: int, seed: int, direction: str = "orig"):
    """One head's shard table: every frame as its original (variant -1) plus ``n_variants`` variants."""
    rng = np.random.default_rng(seed)
    tilt = rng.uniform(-1.5, 1.5, 2)
    centres = rng.uniform(-1.5, 1.5, (n_frames, 3))
    mean_3 = np.float16(centres.mean(axis=0) + rng.normal(0, 0.2, 3)).astype(np.float64)
    frames, variants, scs, masks, poses = [], [], [], [], []
    for f in range(n_frames):
        base = make_pose(_rotation(rng), centres[f])
        for v in range(-1, n_variants):
            pose = base if v < 0 else base @ make_pose(rotation_z_33(rng.uniform(-0.26, 0.26)), np.zeros(3))
            mask = np.ones((1, MAP_H, MAP_W), bool)
            if v >= 0:
                mask[:, :, : rng.integers(0, 3)] = False
            frames.append(f"frame_{f:05d}")
            variants.append(v)
            scs.append(_frame(rng, pose, tilt))
            masks.append(mask)
            poses.append(pose)
    b = len(frames)
    return shards.encode_rows(scene, direction, frames, np.array(variants), np.stack(scs), np.stack(masks),
                              np.tile(K_33, (b, 1, 1)), np.stack(poses), mean_3, f"synthetic-{seed}")


def write_dataset(storage, scenes: list[str], n_frames: int, n_variants: int, seed: int = 0,
                  frames_per_part: int = 0):
    """Shards of ``scenes`` (direction ``orig``) under ``shards/<scene>/orig/part-<k>.parquet``, each
    holding ``frames_per_part`` whole frames (0 = all), and their manifest at
    ``generate/manifest.parquet`` as the generate stage writes it. Returns the manifest table."""
    tables = {scene: scene_rows(scene, n_frames, n_variants, seed=seed * 1000 + k) for k, scene in enumerate(scenes)}
    return write_tables(storage, tables, 1 + n_variants, frames_per_part, f"synthetic-{seed}")


def write_tables(storage, tables: dict, versions: int, frames_per_part: int = 0, fingerprint: str = "synthetic",
                 to_bytes=shards.table_to_parquet_bytes):
    """Write each scene's shard table (``versions`` rows per frame, frame after frame) as shards of
    ``frames_per_part`` frames (0 = all) serialised by ``to_bytes``, and their generate manifest."""
    rows: dict[str, list] = {name: [] for name in manifest.MANIFEST_SCHEMA.names}
    for scene, table in tables.items():
        n_frames = table.num_rows // versions
        step = (frames_per_part or n_frames) * versions
        for part, start in enumerate(range(0, table.num_rows, step)):
            key = f"shards/{scene}/orig/part-{part:05d}.parquet"
            piece = table.slice(start, step)
            data = to_bytes(piece)
            storage.write_bytes(key, data)
            frame_ids = piece.column("frame").to_pylist()
            rows["unit"].append(f"generate/{scene}.orig")
            rows["scene"].append(scene)
            rows["direction"].append("orig")
            rows["key"].append(key)
            rows["rows"].append(piece.num_rows)
            rows["bytes"].append(len(data))
            rows["sha256"].append(hashlib.sha256(data).hexdigest())
            rows["fingerprint"].append(fingerprint)
            rows["frames"].append(frame_ids[::versions])
            rows["frame_row_start"].append(list(range(0, piece.num_rows, versions)))
            rows["variants_per_frame"].append(versions)
    table = pa.Table.from_pydict(rows, schema=manifest.MANIFEST_SCHEMA)
    storage.write_parquet(manifest.manifest_key("generate"), table)
    return table
