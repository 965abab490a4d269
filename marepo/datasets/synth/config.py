"""Settings of the synthetic world (the ``synth`` config section)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Literal

# Bump when a change to the generator changes its output, so completion markers of old data stop matching.
GENERATOR_VERSION = 2


@dataclass
class SynthConfig:
    """Procedural scenes with two hand-held scans each: courtyards (the hard family) or furnished rooms.

    Defaults are Map-free-like: 460 training scenes, about 500 frames per scan, portrait 540x720 frames
    (the DSAC* layout writes the same camera landscape, 720x540). Smaller presets change the sizes only.
    """

    # courtyard: repeating facades, sky, the query relit and far from the mapping scan (hard for ACE);
    # indoor: a furnished room, non-repeating surfaces, the query revisiting nearby (7-Scenes-like).
    # docs/synthetic_world.md describes both.
    world: Literal["courtyard", "indoor"] = "courtyard"
    scenes: int = 460
    frames_per_scan: int = 500
    width: int = 540           # Map-free portrait frame; the dsac layout swaps to landscape
    height: int = 720
    # Courtyard only (rooms draw their size from 7-Scenes' range): half-size of the courtyard (walls at
    # about +-extent_m); cameras stay within 0.65 extent_m of its centre, so with 7.5 m every camera is
    # within 10 m of the first one (Map-free-like scale).
    extent_m: float = 7.5
    objects: int = 9           # courtyard: boxes, cylinders, spheres; indoor: the table + pieces of furniture
    seed: int = 0              # scene i is generated from (seed, i) alone
    supersample: int = 1       # colour rays per pixel axis (2 = 4 rays per pixel, area-averaged)
    jpeg_quality: int = 95
    write_depth: bool = True   # 16-bit mm z-depth next to every frame
    calibration: Literal["focal", "K"] = "focal"  # dsac layout: single focal (7-Scenes style) or 3x3 K
    sensor_noise: float = 1.5  # std of per-pixel noise in 8-bit levels
    # True: the query scan is another visit, as Map-free (courtyard: sun moved, new exposure and white
    # balance; indoor: same lamps, mild exposure and white-balance change); False: both scans under the
    # mapping scan's light, as 7-Scenes (same room, same lamps).
    relight_query: bool = True

    def validate(self) -> None:
        if self.world not in ("courtyard", "indoor"):
            raise ValueError(f"world: expected 'courtyard' or 'indoor', got {self.world!r}")
        if self.scenes < 1 or self.frames_per_scan < 2:
            raise ValueError("scenes must be >= 1 and frames_per_scan >= 2")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"width/height: expected at least 16 pixels, got {self.width}x{self.height}")
        if not 2.0 <= self.extent_m <= 50.0:
            raise ValueError(f"extent_m: expected 2..50 metres, got {self.extent_m}")
        if not 1 <= self.objects <= 40:
            raise ValueError(f"objects: expected 1..40, got {self.objects}")
        if self.supersample not in (1, 2, 3, 4):
            raise ValueError(f"supersample: expected 1..4, got {self.supersample}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, got {self.jpeg_quality}")
        if self.sensor_noise < 0:
            raise ValueError(f"sensor_noise: expected >= 0, got {self.sensor_noise}")

    def image_size(self, layout: str) -> tuple[int, int]:
        """``(width, height)`` written for ``layout``: as configured for Map-free, landscape for dsac."""
        if layout == "dsac":
            return max(self.width, self.height), min(self.width, self.height)
        return self.width, self.height

    def scene_fingerprint(self, layout: str, index: int) -> str:
        """Hash of everything that determines scene ``index``'s files (not the scene count)."""
        settings = asdict(self)
        settings.pop("scenes")
        if self.relight_query:  # the default, and the only behaviour before the option: scenes keep their hash
            settings.pop("relight_query")
        if self.world == "courtyard":  # likewise the default world
            settings.pop("world")
        payload = json.dumps({"version": GENERATOR_VERSION, "layout": layout, "index": index, **settings},
                             sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]
