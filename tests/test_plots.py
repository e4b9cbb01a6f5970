"""plots: the GIF's shared palette keeps the camera's grays gray and the plot's colours true."""

import numpy as np

from jaxuav import plots

BLUE = (31, 119, 180)  # matplotlib's tab:blue, the trail's colour


def _frames():
    out = []
    for t in range(3):
        a = np.empty((40, 300, 3), np.uint8)
        a[:] = np.arange(300, dtype=np.int32)[None, :, None] * 255 // 299  # every gray level
        a[30 + t : 34 + t, 10 * t : 10 * t + 40] = BLUE
        a[:4, -20:] = (214, 39, 40)
        out.append(a)
    return out


def test_gif_frames_keep_grays_and_colours():
    frames = _frames()
    paletted = plots._paletted(frames)
    assert len({tuple(p.getpalette()) for p in paletted}) == 1  # one palette: no flicker
    for a, p in zip(frames, paletted):
        back = np.asarray(p.convert("RGB")).astype(int)
        gray = np.ptp(a.astype(int), axis=-1) == 0
        assert np.ptp(back[gray], axis=-1).max() == 0  # no tint
        assert np.abs(back[gray] - a[gray]).max() <= 1  # 192 levels: within 255 / 191 / 2
        assert np.abs(back[~gray] - a[~gray].astype(int)).max() <= 2
