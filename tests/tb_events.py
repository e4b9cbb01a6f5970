"""TensorBoard event files read back, for tests: tensorboardX writes them and has no reader,
and the `tensorboard` package is not a dependency. An event file is TFRecords (uint64 length,
uint32 crc of it, the serialized Event, uint32 crc of it) of tensorboardX's own protos."""

import pathlib
import struct


def events(logdir):
    """Every Event of every events.out.tfevents.* file under `logdir`, files in name order."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(pathlib.Path(logdir).rglob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event()
            event.ParseFromString(data[i + 12 : i + 12 + n])
            out.append(event)
            i += 12 + n + 4
    return out


def summaries(logdir):
    """[(step, Summary.Value)] of every summary value under `logdir`."""
    return [(e.step, v) for e in events(logdir) for v in e.summary.value]


def scalars(logdir) -> dict:
    """{tag: {step: value}} of the simple scalars."""
    out = {}
    for step, v in summaries(logdir):
        if v.WhichOneof("value") == "simple_value":
            out.setdefault(v.tag, {})[step] = v.simple_value
    return out


def images(logdir) -> dict:
    """{tag: {step: (height, width, colorspace)}} of the images."""
    out = {}
    for step, v in summaries(logdir):
        if v.HasField("image"):
            out.setdefault(v.tag, {})[step] = (v.image.height, v.image.width, v.image.colorspace)
    return out


def hparams(logdir) -> list[dict]:
    """The hparams of each session start written under `logdir` ({name: value})."""
    from tensorboardX.proto.plugin_hparams_pb2 import HParamsPluginData

    out = []
    for _, v in summaries(logdir):
        if v.tag == "_hparams_/session_start_info":
            data = HParamsPluginData()
            data.ParseFromString(v.metadata.plugin_data.content)
            out.append({k: getattr(x, x.WhichOneof("kind")) for k, x in data.session_start_info.hparams.items()})
    return out


def tags(logdir) -> list[str]:
    return [v.tag for _, v in summaries(logdir)]
