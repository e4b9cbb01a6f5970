"""plots: the GIF's shared palette keeps the camera's grays gray and the plot's colours true;
metrics of a run still writing are read."""

import json

import numpy as np
import pytest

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


def test_metrics_of_a_run_still_writing_are_read(tmp_path, capsys):
    rows = [{"chunk": 0, "env_steps": 8}, {"chunk": 1, "env_steps": 16}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"chunk": 2, "env')
    assert plots.load_metrics(tmp_path) == rows  # the line being written is left out
    assert "cut off" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        plots.load_metrics(tmp_path / "elsewhere")
