"""The encoder cache: `encoder = "auto"` reads frames through the encoder trained for the run's
camera on the family `SCENE`, found here or trained here first.

    <cache>/encoders/<key>/     checkpoint/, report.json, reconstructions.png (encoder.train's)

<cache> is $JAXUAV_CACHE_DIR, else ~/.cache/jaxuav. The key is a hash of the encoder's whole
config (the camera included), the family's TOML text, the checkpoint format and the package's
version, so a changed camera, family, default or release trains a new one and never reads an
old one; a change to the training code within a version is not in the key (delete the cache
after one). A run records the directory it read, not "auto": its resume and eval.py read that
encoder, and refuse in one line naming the directory if the cache was cleared since.

An encoder is written under a temporary name and renamed into place when complete
(report.json written last), so a run stopped while training one leaves nothing that a later
run would take for an encoder; a lock file beside it lets one process train it while the
others wait.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import pathlib
import shutil
import time
from typing import Callable

import jaxuav
from jaxuav import fields as F
from jaxuav.encoder.model import EncoderConfig
from jaxuav.encoder.train import FORMAT_VERSION, train
from jaxuav.sim import scene as sc

AUTO = "auto"
SCENE = "random"  # scenes/random.toml: random layouts of every obstacle kind (Kulkarni & Alexis 2024 train on many)


def cache_root() -> pathlib.Path:
    return pathlib.Path(os.environ.get("JAXUAV_CACHE_DIR") or pathlib.Path.home() / ".cache" / "jaxuav")


def key(config: EncoderConfig, scene_text: str) -> str:
    """The cache key of an encoder trained with `config` on the scene of `scene_text`."""
    blob = json.dumps({"config": F.to_dict(config), "scene": scene_text, "format_version": FORMAT_VERSION,
                       "version": jaxuav.__version__}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cached(camera, log: Callable[[str], None] = print, config: EncoderConfig | None = None,
           scene=SCENE) -> tuple[pathlib.Path, str]:
    """(directory, how) of the cache's encoder for frames of `camera` (an `env.camera`):
    `config` (default: EncoderConfig's defaults) with that camera, trained on `scene` (a name
    in scenes/ or a path). `how` says where it came from: found in the cache, or trained into
    it now (and in how long)."""
    config = dataclasses.replace(config or EncoderConfig(), camera=camera)
    path = sc.scene_path(scene)
    text = sc.read_text(path)
    d = cache_root() / "encoders" / key(config, text)
    if (d / "report.json").is_file():
        return d, "found in the encoder cache"
    d.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # One process trains a key's encoder; the others (runs started together, an experiment's
    # runs at once) wait for it and find it.
    with open(d.with_name(f"{d.name}.lock"), "w") as lock:
        if not _try_lock(lock):
            log(f"encoder: waiting for another process training the encoder of this camera into {d}")
            fcntl.flock(lock, fcntl.LOCK_EX)
        if (d / "report.json").is_file():
            return d, f"found in the encoder cache after {time.perf_counter() - t0:.0f} s of waiting"
        log(f"encoder: none in the cache for this camera ({camera.height} x {camera.width}); training one on "
            f"{path.name} into {d}")
        tmp = d.with_name(f"{d.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            train(path, config, tmp, log=log, scene_text=text)
            if d.exists():
                shutil.rmtree(d)  # no report.json: not an encoder (one is only renamed into place whole)
            os.replace(tmp, d)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return d, f"trained into the encoder cache in {time.perf_counter() - t0:.0f} s"


def _try_lock(f) -> bool:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def resolve(cfg, log: Callable[[str], None] = print, config: EncoderConfig | None = None, scene=SCENE):
    """`cfg` (a TrainConfig) with `encoder = "auto"` replaced by the cache's encoder for its
    camera, and a line naming it said to `log`; any other config as it is. The run then
    records the directory, so its resume and eval.py read that encoder, never another."""
    if cfg.encoder != AUTO:
        return cfg
    d, how = cached(cfg.env.camera, log, config, scene)
    log(f"encoder: auto: {d} ({how})")
    return dataclasses.replace(cfg, encoder=str(d))
