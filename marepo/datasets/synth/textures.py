"""Procedural surface textures, evaluated per hit point on 2-D surface coordinates in metres.

Every pattern is band-limited by the pixel footprint ``fp_n`` (metres per pixel on the surface): detail
finer than about two pixels fades to its mean instead of aliasing, which is the texture filtering that
replaces supersampling by default. All functions are vectorised over ``N`` points, float32.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

F32 = np.float32


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point (wrapping uint32 arithmetic)."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((seed * 0x9E3779B1) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(F32) * F32(1.0 / (1 << 24))


_LATTICE_BITS = 9
_LATTICE_MASK = (1 << _LATTICE_BITS) - 1
_lattice_cache: list[np.ndarray] = []


def _lattice() -> np.ndarray:
    """A fixed 512x512 table of lattice values (flattened, cache-sized): one gather per corner, no hash."""
    if not _lattice_cache:
        n = 1 << _LATTICE_BITS
        iy, ix = np.mgrid[0:n, 0:n]
        _lattice_cache.append(_hash01(ix.ravel(), iy.ravel(), 0x5EED))
    return _lattice_cache[0]


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing; ``seed`` picks a region of the lattice."""
    table = _lattice()
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    ix = x0.astype(np.int32) + np.int32((seed * 7919) & 0xFFFF)
    iy = y0.astype(np.int32) + np.int32((seed * 104729 >> 3) & 0xFFFF)
    ix0 = ix & _LATTICE_MASK
    ix1 = (ix + 1) & _LATTICE_MASK
    row0 = (iy & _LATTICE_MASK) << _LATTICE_BITS
    row1 = ((iy + 1) & _LATTICE_MASK) << _LATTICE_BITS
    sx = fx * fx * (F32(3) - F32(2) * fx)
    sy = fy * fy * (F32(3) - F32(2) * fy)
    a = table.take(row0 + ix0)
    b = table.take(row0 + ix1)
    c = table.take(row1 + ix0)
    d = table.take(row1 + ix1)
    top = a + (b - a) * sx
    bottom = c + (d - c) * sx
    return top + (bottom - top) * sy


def lod_weight(freq: float, fp_n: np.ndarray) -> np.ndarray:
    """1 while a pattern of ``freq`` cycles/m spans >= 4 pixels, fading to 0 at 2 pixels (Nyquist)."""
    return np.clip(F32(2.0) - F32(4.0 * freq) * fp_n, F32(0), F32(1))


def fbm(u: np.ndarray, v: np.ndarray, fp_n: np.ndarray, seed: int, base_freq: float, octaves: int,
        gain: float = 0.5) -> np.ndarray:
    """Fractal value noise in [0, 1]: ``octaves`` doublings from ``base_freq`` cycles/m, footprint-filtered."""
    total = np.zeros_like(u)
    norm = 0.0
    amp = 1.0
    freq = base_freq
    fp_min = float(fp_n.min()) if fp_n.size else 0.0
    for k in range(octaves):
        if freq * fp_min >= 0.5:  # this and all finer octaves are below the pixel size everywhere
            norm += amp * (1 - gain ** (octaves - k)) / (1 - gain)
            break
        # A fixed per-octave rotation and offset keeps the lattices of different octaves from lining up.
        ang = 0.5 + 1.7 * k
        c, s = F32(np.cos(ang) * freq), F32(np.sin(ang) * freq)
        x = u * c - v * s + F32(17.3 * k)
        y = u * s + v * c - F32(9.1 * k)
        w = lod_weight(freq, fp_n)
        total += F32(amp) * (w * (value_noise(x, y, seed + 101 * k) - F32(0.5)))
        norm += amp
        amp *= gain
        freq *= 2.0
    return F32(0.5) + total / F32(norm) * F32(1.6)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), F32(0), F32(1))
    return t * t * (F32(3) - F32(2) * t)


def stripes(u, v, fp_n, freq: float, angle: float) -> np.ndarray:
    s = u * F32(np.cos(angle)) + v * F32(np.sin(angle))
    wave = np.tanh(F32(3.0) * np.sin(F32(2 * np.pi * freq) * s))
    return F32(0.5) + F32(0.5) * wave * lod_weight(freq, fp_n)


def checker(u, v, fp_n, freq: float, angle: float) -> np.ndarray:
    c, s = F32(np.cos(angle)), F32(np.sin(angle))
    a = u * c - v * s
    b = u * s + v * c
    prod = np.sin(F32(np.pi * freq) * a) * np.sin(F32(np.pi * freq) * b)
    return F32(0.5) + F32(0.5) * np.tanh(F32(6.0) * prod) * lod_weight(freq / 2, fp_n)


def bricks(u, v, fp_n, width_m: float, height_m: float, mortar_m: float, seed: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """Running-bond bricks or tiles: ``(inside_n in [0,1], tone_n in [0,1) per brick)``."""
    row = np.floor(v / F32(height_m))
    shifted = u + F32(0.5 * width_m) * (row % 2)
    col = np.floor(shifted / F32(width_m))
    fu = shifted / F32(width_m) - col
    fv = v / F32(height_m) - row
    edge = np.minimum(np.minimum(fu, 1 - fu) * F32(width_m), np.minimum(fv, 1 - fv) * F32(height_m))
    blur = np.maximum(fp_n, F32(1e-4))
    inside = _smoothstep(F32(mortar_m) - blur, F32(mortar_m) + blur, edge)
    # When a mortar line is thinner than a pixel, show its area-weighted average instead.
    coverage = F32(1.0) - F32(2 * mortar_m) * (F32(1 / width_m) + F32(1 / height_m))
    fade = lod_weight(1.0 / (2 * mortar_m), fp_n)
    inside = inside * fade + coverage * (F32(1) - fade)
    tone = _hash01(col.astype(np.int64), row.astype(np.int64), seed)
    return inside, tone


def blobs(u, v, fp_n, seed: int, freq: float, threshold: float) -> np.ndarray:
    n = fbm(u, v, fp_n, seed, freq, 3, gain=0.45)
    return _smoothstep(F32(threshold - 0.04), F32(threshold + 0.04), n)


def sparse_marks(u, v, fp_n, seed: int, cell_m: float, density: float) -> tuple[np.ndarray, np.ndarray]:
    """Sharp-edged ellipses (paint spots, labels, stickers) in ``density`` of the cells of a ``cell_m`` grid.

    ``(coverage_n in [0, 1], tone_n in [0, 1) per mark)``. Each mark lies inside its own cell, with
    position, size, shape and orientation hashed from the cell, so no two marks repeat; marks smaller
    than about a pixel fade to their area mean.
    """
    cu, cv = np.floor(u / F32(cell_m)), np.floor(v / F32(cell_m))
    iu, iv = cu.astype(np.int64), cv.astype(np.int64)
    present = _hash01(iu, iv, seed) < F32(density)
    radius = F32(0.12) + F32(0.2) * _hash01(iu, iv, seed + 1)            # major semi-axis, in cells
    aspect = F32(0.25) + F32(0.75) * _hash01(iu, iv, seed + 2)
    angle = F32(np.pi) * _hash01(iu, iv, seed + 3)
    du = u / F32(cell_m) - cu - (radius + (F32(1) - F32(2) * radius) * _hash01(iu, iv, seed + 4))
    dv = v / F32(cell_m) - cv - (radius + (F32(1) - F32(2) * radius) * _hash01(iu, iv, seed + 5))
    c, s = np.cos(angle), np.sin(angle)
    a, b = du * c + dv * s, (dv * c - du * s) / aspect
    dist_m = (np.sqrt(a * a + b * b) - radius) * F32(cell_m) * aspect    # ~ metres to the edge, < 0 inside
    blur = np.maximum(fp_n, F32(1e-4))
    inside = F32(1) - _smoothstep(-blur, blur, dist_m)
    fade = lod_weight(1.0 / (0.3 * cell_m), fp_n)
    mean = F32(density * np.pi * 0.22 ** 2 * 0.62)  # expected coverage: mean area of a mark per cell
    coverage = np.where(present, inside, F32(0)) * fade + mean * (F32(1) - fade)
    return coverage, _hash01(iu, iv, seed + 6)


@dataclass
class Material:
    """A procedural surface: palette, one structured pattern and multi-scale noise."""

    kind: str                 # "bricks", "tiles", "stripes", "checker", "blobs", "noise", "marks"
    colours: np.ndarray       # (4, 3) float32 linear RGB palette
    seed: int
    base_freq: float          # cycles/m of the coarsest noise octave
    pattern_freq: float       # cycles/m of stripes/checker/blobs
    angle: float
    cell_w: float             # brick/tile size in metres
    cell_h: float
    strength: float           # how strongly the pattern shows over the noise

    def shade(self, u: np.ndarray, v: np.ndarray, fp_n: np.ndarray) -> np.ndarray:
        """Albedo ``(N, 3)`` in [0, 1] at surface coordinates ``u, v`` (metres)."""
        c = self.colours
        big = fbm(u, v, fp_n, self.seed, self.base_freq, 7)
        albedo = c[0] + (c[1] - c[0]) * big[:, None]
        if self.kind in ("bricks", "tiles"):
            mortar = 0.02 if self.kind == "bricks" else 0.012
            inside, tone = bricks(u, v, fp_n, self.cell_w, self.cell_h, mortar, self.seed + 7)
            cell_colour = c[2] + (c[3] - c[2]) * tone[:, None]
            cell = albedo * F32(1 - self.strength) + cell_colour * F32(self.strength)
            albedo = c[0][None] * F32(0.5) + (cell - c[0][None] * F32(0.5)) * inside[:, None]
        elif self.kind == "noise":
            spots = fbm(u, v, fp_n, self.seed + 3, self.pattern_freq, 5)
            albedo = albedo + (c[2] - albedo) * (F32(self.strength) * spots[:, None])
        elif self.kind == "marks":  # non-repeating noise with sparse sharp marks at two scales (indoor)
            spots = fbm(u, v, fp_n, self.seed + 3, self.pattern_freq, 5)
            albedo = albedo + (c[2] - albedo) * (F32(self.strength) * spots[:, None])
            for k, (cell_m, density) in enumerate(((self.cell_w, 0.35), (self.cell_w / 3.5, 0.3))):
                marks, tone = sparse_marks(u, v, fp_n, self.seed + 17 + 7 * k, cell_m, density)
                # Dark or light marks in the surface's accent colour: the contrast of print, stains and labels.
                dark, light = c[3 - k] * F32(0.15), F32(0.45) + F32(0.55) * c[3 - k]
                mark_colour = np.where(tone[:, None] < F32(0.5), dark, light)
                albedo = albedo + (mark_colour - albedo) * marks[:, None]
        else:
            if self.kind == "stripes":
                p = stripes(u, v, fp_n, self.pattern_freq, self.angle)
            elif self.kind == "checker":
                p = checker(u, v, fp_n, self.pattern_freq, self.angle)
            else:
                p = blobs(u, v, fp_n, self.seed + 5, self.pattern_freq, 0.55)
            albedo = albedo + (c[2] - albedo) * (F32(self.strength) * p[:, None])
        # Weathering at a few decimetres and grain at centimetres make every patch locally distinctive.
        stains = fbm(u, v, fp_n, self.seed + 13, self.base_freq * 6.0, 3)
        grain = fbm(u, v, fp_n, self.seed + 11, self.base_freq * 24.0, 3)
        shade = (F32(0.65) + F32(0.7) * stains) * (F32(0.6) + F32(0.8) * grain)
        return np.clip(albedo * shade[:, None], 0.0, 1.0)


def scene_palette(rng: np.random.Generator, n: int = 10) -> np.ndarray:
    """``(n, 3)`` linear-RGB colours around two or three scene hues, varied in saturation and value."""
    hues = rng.uniform(0, 1, size=rng.integers(2, 4))
    out = []
    for _ in range(n):
        h = (rng.choice(hues) + rng.normal(0, 0.04)) % 1.0
        s = rng.uniform(0.1, 0.8)
        val = rng.uniform(0.2, 0.95)
        out.append(colorsys.hsv_to_rgb(h, s, val))
    return np.asarray(out, dtype=F32) ** F32(2.2)


KINDS_WALL = ("bricks", "tiles", "stripes", "noise", "blobs", "checker")
KINDS_OBJECT = ("stripes", "checker", "blobs", "noise", "tiles", "bricks")
KINDS_GROUND = ("tiles", "noise", "blobs", "bricks")


def indoor_material(rng: np.random.Generator, palette: np.ndarray) -> Material:
    """A "marks" surface (indoor world): its own seed, so no two surfaces of a scene share a pattern."""
    colours = palette[rng.choice(len(palette), size=4, replace=False)]
    return Material(kind="marks", colours=colours.astype(F32), seed=int(rng.integers(1, 2**31 - 1)),
                    base_freq=float(rng.uniform(0.3, 1.0)), pattern_freq=float(rng.uniform(1.5, 5.0)),
                    angle=0.0, cell_w=float(rng.uniform(0.15, 0.35)), cell_h=0.0,
                    strength=float(rng.uniform(0.4, 0.8)))


def random_material(rng: np.random.Generator, palette: np.ndarray, kinds: tuple[str, ...]) -> Material:
    colours = palette[rng.choice(len(palette), size=4, replace=False)]
    kind = str(rng.choice(kinds))
    cell_w = float(rng.uniform(0.2, 0.6))
    return Material(kind=kind, colours=colours.astype(F32), seed=int(rng.integers(1, 2**31 - 1)),
                    base_freq=float(rng.uniform(0.15, 0.6)), pattern_freq=float(rng.uniform(0.8, 4.0)),
                    angle=float(rng.uniform(0, np.pi)), cell_w=cell_w,
                    cell_h=cell_w * float(rng.uniform(0.3, 1.0)) if kind == "bricks" else cell_w,
                    strength=float(rng.uniform(0.5, 0.9)))
