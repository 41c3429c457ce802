"""The demo's sample sequence, rendered on first use into a cache folder.

The package ships no images: `sample_sequence()` renders the 40-frame synthetic stereo circle
(320x240, exact ground truth, about 2 s of CPU) the first time it is asked for and reuses it
after. The render is seeded and byte-for-byte the same as the repository's
`sample_sequences/synthetic_circle`, which is a copy of it for readers of the checkout.

Cache folder: `$VSLAM_CACHE_DIR`, else `$XDG_CACHE_HOME/vslam`, else `~/.cache/vslam`.
"""

from __future__ import annotations

import os
from pathlib import Path

from vslam.synthetic.rig import RenderConfig

#: The sample: a quarter circle of radius 2 m in a textured 10 x 10 x 4 m room, 40 stereo frames
#: at 10 Hz, 12 cm baseline. Every field is spelt out, so a changed default elsewhere cannot
#: change the sample.
SAMPLE_CONFIG = RenderConfig(
    width=320,
    height=240,
    fx=225.0,
    fy=225.0,
    cx=None,
    cy=None,
    baseline=0.12,
    num_frames=40,
    rate_hz=10.0,
    trajectory="circle",
    radius=2.0,
    turns=0.25,
    line_length=6.0,
    room_size=(10.0, 10.0, 4.0),
    camera_height=1.5,
    heading_offset_deg=30.0,
    height_amplitude=0.1,
    pitch_amplitude_deg=4.0,
    roll_amplitude_deg=2.0,
    num_pillars=4,
    texel_size=0.005,
    blur_sigma=0.5,
    noise_sigma=1.0,
    seed=0,
)


def cache_dir() -> Path:
    """Where vslam keeps what it renders on first use (see the module docstring)."""
    explicit = os.environ.get("VSLAM_CACHE_DIR")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "vslam"


def sample_sequence(cache: Path | None = None) -> Path:
    """The sample sequence's folder (vslam folder format), rendered the first time.

    Args:
        cache: the cache folder (default: `cache_dir()`); the sample goes in `cache/samples/`.
    Raises:
        OSError: the cache folder cannot be written; the message names it and the variable
            that moves it.
    """
    from vslam.synthetic.render import cached_sequence

    root = (cache or cache_dir()) / "samples"
    try:
        return cached_sequence(SAMPLE_CONFIG, root)
    except OSError as exc:
        raise OSError(
            f"cannot render the sample sequence into {root}: {exc}; set VSLAM_CACHE_DIR to a "
            "writable folder"
        ) from exc
