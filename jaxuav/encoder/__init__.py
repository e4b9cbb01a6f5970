"""A pretrained depth encoder: a convolutional autoencoder trained on depth frames that the
fused caster renders from random poses in random layouts of a scene, entirely on the device
(the "deep collision encoder" of Kulkarni & Alexis 2024, Aerial Gym), so that a policy can
learn on its latent instead of raw images.

    model.py    EncoderConfig (the section), make_autoencoder -> init, preprocess, encode, decode
    data.py     make_frames (layouts, collision-free poses, frames and targets on the device),
                inflate and collision_depth (the collision target), sample_pose
    train.py    train (the jitted lax.scan of Adam steps, held-out errors, checkpoint,
                report.json, reconstructions.png), fit, load, read_meta, frozen (a
                FrozenEncoder for `CorridorEnv(encoder=...)`: training on latents)
    cache.py    the encoder cache of `encoder = "auto"`: cached (found, or trained into it),
                resolve (a TrainConfig's "auto" replaced by the cache's directory)
    cli.py      `python -m jaxuav.encoder train --scene ... --out ...` (main); __main__.py runs it

Same layer as the agents: it imports from fields, sim and envs only.
"""

from jaxuav.encoder.model import (TARGETS, AutoEncoder, EncoderConfig, FrozenEncoder, make_autoencoder, reduce_frame,
                                  stage_shapes)
from jaxuav.encoder.data import POSE_CANDIDATES, Frames, clearance, collision_depth, inflate, make_frames, sample_pose
from jaxuav.encoder.train import (PROBE_FRAMES, EncoderCheckpointError, fit, frozen, held_out_keys, load, make_trainer,
                                  probe_images, read_meta, save, train)
from jaxuav.encoder.cli import main

__all__ = [
    "POSE_CANDIDATES", "PROBE_FRAMES", "TARGETS", "AutoEncoder", "EncoderCheckpointError", "EncoderConfig", "Frames",
    "FrozenEncoder", "frozen",
    "clearance", "collision_depth", "fit", "held_out_keys", "inflate", "load", "main", "make_autoencoder", "make_frames", "make_trainer",
    "probe_images", "read_meta", "reduce_frame", "sample_pose", "save", "stage_shapes", "train",
]
