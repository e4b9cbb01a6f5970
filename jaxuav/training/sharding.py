"""Training over several devices and hosts with JAX's own SPMD runtime: a 1-D mesh along the
drones.

    parallel = Parallel(devices=0)           # 0: every device of every process
    initialize(parallel)                     # jax.distributed.initialize, with several processes
    mesh = make_mesh(parallel.devices)       # jax.sharding.Mesh, one axis: DRONES

What lies where (`program.state_shardings` names it for every part of the TrainState):

    drones       env states, the actor's memory: [num_drones, ...] split along the drones;
                 the replay: [capacity, num_drones, ...] split along its drone axis, so each
                 device keeps the rows of its own drones and writes them where it steps them
    replicated   SAC parameters, target parameters, optimiser states, alpha, the RNG key,
                 the counters, the replay's pointer and fill level, the demonstrations

Acting, stepping the env and writing the replay run per device under `jax.shard_map`
(`spread`): each device vmaps its own share of the drones, with no communication. The
update is left to XLA's sharding propagation (jit with the TrainState's shardings as in and
out shardings): the sampled batch of windows is constrained to lie split along its window
axis (`split_batch`), the parameters are replicated, so each device runs the losses and
their gradients over its share of the windows and XLA all-reduces the gradients' sum (the
losses are means over the batch, so that is the mean gradient of the whole batch, as on one
device); every device then applies the same optax step to the same replicated state.

The replay sample stays the 1-device run's: the windows' start rows and drones are drawn
from the replicated key exactly as `replay.sample` draws them, and `gather_windows` fetches
each window from the device that holds its drone (every device gathers all windows with
the indices of other devices' drones masked to zero, then a psum adds them; adding zeros is
exact), so the same seed gives the same windows on any device count. What differs between
device counts is only the order of floating-point sums (the gradients' all-reduce, the
metrics' sums over drones), so runs agree within float tolerance, not bit for bit.

On one device `spread` and `gather_windows` are the plain functions and `split_batch` does
nothing: the program is the unsharded one.

Several processes (one per host) run the same program over one global mesh
(`jax.distributed`): every process runs `fit`'s loop and every jitted call; process 0 alone
writes the run directory (`is_writer`), its checkpoints from a host copy of the whole state
(`host_copy`), and the decisions to stop are process 0's (`agree`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxuav import fields as F
from jaxuav.fields import ConfigError, static

DRONES = "drones"  # the mesh's one axis

# The environment variables `Parallel.from_environ` reads: JAX's own name for the coordinator's
# address, and the same prefix for the two numbers it reads only from cluster managers.
ENVIRON = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
           "process_id": "JAX_PROCESS_ID"}


@dataclass(frozen=True)
class Parallel:
    """Where a run's drones are stepped: how many devices, and which process of how many.

    Not part of a run's TrainConfig: the device count changes no result beyond float
    tolerance, so a run written on one count resumes on another."""

    devices: int = static(0, "devices the drones are split over, all processes together; 0: every device")
    coordinator: str | None = static(None, "host:port of process 0's jax.distributed coordinator; null: one "
                                           "process (or $JAX_COORDINATOR_ADDRESS)")
    num_processes: int = static(1, "processes of the run, one per host (or $JAX_NUM_PROCESSES)")
    process_id: int = static(0, "this process's index, 0 to num_processes - 1 (or $JAX_PROCESS_ID)")

    def __post_init__(self):
        F.check(self)

    def problems(self) -> list[str]:
        out = []
        if self.devices < 0:
            out.append(f"devices = {self.devices}: expected >= 0 (0: every device)")
        if self.num_processes < 1:
            out.append(f"num_processes = {self.num_processes}: expected >= 1")
        elif not 0 <= self.process_id < self.num_processes:
            out.append(f"process_id = {self.process_id}: expected 0 to num_processes - 1 = {self.num_processes - 1}")
        if self.num_processes > 1 and not self.coordinator:
            out.append(f"num_processes = {self.num_processes}: several processes need a coordinator "
                       "(host:port of process 0)")
        return out

    @classmethod
    def from_environ(cls, environ=None, **given) -> "Parallel":
        """The fields `given` (None: not given), the others from ENVIRON's variables, else the
        defaults; a variable that is not an integer where one is expected is refused by name."""
        environ = os.environ if environ is None else environ
        values = {}
        for f in dataclasses.fields(cls):
            v = given.get(f.name)
            if v is None and f.name in ENVIRON and environ.get(ENVIRON[f.name]):
                raw = environ[ENVIRON[f.name]]
                if f.name != "coordinator":
                    try:
                        raw = int(raw)
                    except ValueError:
                        raise ConfigError([f"${ENVIRON[f.name]} = {raw!r}: expected an integer"]) from None
                v = raw
            if v is not None:
                values[f.name] = v
        return F.build(cls, values)


def initialize(parallel: Parallel) -> None:
    """Join the run's other processes (`jax.distributed.initialize`) when it has several; call
    before anything touches a device. Collectives between CPU processes go over gloo."""
    if parallel.num_processes == 1:
        return
    # Read by the CPU client alone; a GPU's collectives are NCCL's whatever it says.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(parallel.coordinator, parallel.num_processes, parallel.process_id)


def refusal(num_drones: int, devices: int) -> str | None:
    """The one-line refusal of a run whose drones do not split evenly over its devices (every
    device steps the same share), or None when they do."""
    if num_drones % devices == 0:
        return None
    return (f"num_drones = {num_drones}: does not divide over {devices} devices (each steps an equal share); "
            f"use a multiple of {devices}, or --devices with a count that divides {num_drones}")


def make_mesh(devices: int = 0) -> Mesh:
    """A 1-D mesh (axis DRONES) over the first `devices` of `jax.devices()` (0: all of them, of
    every process). With several processes the mesh holds every device: a process left out
    would have nothing to step."""
    found = jax.devices()
    if devices > len(found):
        raise ConfigError([f"devices = {devices}: only {len(found)} {found[0].platform} devices are visible"])
    if devices and devices != len(found) and jax.process_count() > 1:
        raise ConfigError([f"devices = {devices}: a run over {jax.process_count()} processes uses all their "
                           f"{len(found)} devices (devices = 0)"])
    return Mesh(np.array(found[: devices or len(found)]), (DRONES,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def along(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Split along array axis `axis` over the mesh's devices."""
    return NamedSharding(mesh, P(*([None] * axis), DRONES))


def spread(mesh: Mesh, f: Callable, in_specs, out_specs) -> Callable:
    """`f` run per device on its share (`jax.shard_map`); `f` itself on one device."""
    if mesh.size == 1:
        return f
    # Unchecked: MJX's integrators scan from carries built of constants (unvarying over the
    # mesh) into per-drone values (varying), which shard_map's type check refuses. `f` holds
    # no collective, and what it returns replicated (the replay's pointer and fill level) is
    # computed from replicated inputs alone.
    return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def gather_windows(mesh: Mesh) -> Callable | None:
    """A replacement for `replay.take` over a replay split along its drone axis, or None on one
    device (where the plain indexing is the program). The windows come back replicated, each
    exactly as one device would have gathered it: see the module docstring."""
    if mesh.size == 1:
        return None

    def local(data, rows, drones):
        per_device = jax.tree.leaves(data)[0].shape[1]
        idx = drones - jax.lax.axis_index(DRONES) * per_device
        here = (idx >= 0) & (idx < per_device)
        idx = jnp.clip(idx, 0, per_device - 1)

        def one(a):
            w = a[rows, idx[:, None]]  # [batch, length, ...]
            mine = here.reshape(here.shape + (1,) * (w.ndim - 1))
            if w.dtype == jnp.bool_:  # a psum adds numbers
                return jax.lax.psum(jnp.where(mine, w, False).astype(jnp.uint8), DRONES).astype(jnp.bool_)
            return jax.lax.psum(jnp.where(mine, w, jnp.zeros((), w.dtype)), DRONES)

        return jax.tree.map(one, data)

    return jax.shard_map(local, mesh=mesh, in_specs=(P(None, DRONES), P(), P()), out_specs=P())


def split_batch(mesh: Mesh, batch_size: int) -> Callable:
    """Constrains a batch of windows (leaves [batch_size, ...]) to lie split along its windows,
    so that XLA partitions the update over them; where the batch does not divide over the
    devices, it stays replicated and every device runs the whole update (the same numbers)."""
    if mesh.size == 1 or batch_size % mesh.size:
        return lambda batch: batch
    return lambda batch: jax.lax.with_sharding_constraint(batch, along(mesh))


def is_writer() -> bool:
    """Whether this process writes the run's files: process 0 of a run over several, or the
    one process."""
    return jax.process_index() == 0


def host_copy(tree):
    """`tree` as numpy arrays on this host, whole: with several processes every process takes
    part (an all-gather of the leaves not all on this host's devices)."""
    if jax.process_count() == 1:
        return jax.tree.map(np.array, tree)
    return jax.tree.map(lambda x: np.array(multihost_utils.process_allgather(x, tiled=True)
                                           if isinstance(x, jax.Array) and not x.is_fully_addressable else x),
                        tree)


def agree(value):
    """Process 0's `value` on every process (a decision to stop: a process that stopped alone
    would leave the others waiting in the next chunk's collectives); `value` itself with one
    process."""
    if jax.process_count() == 1:
        return value
    return multihost_utils.broadcast_one_to_all(np.asarray(value)).item()
