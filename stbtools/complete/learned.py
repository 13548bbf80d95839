"""The learned completion method: a small PointNet that predicts where a berry's shape sits.

Strawberries differ little in shape and much in pose, and the published ground truths are one
template in many poses. So instead of regressing free points (PointAttN: 36.7 M parameters), the
network predicts a rigid pose (6-D rotation, translation) of a canonical berry shape that it
learns jointly; the completed cloud is that shape in that pose. That is about 0.7 M parameters,
runs in a few milliseconds per berry on a CPU, and cannot produce a shape that is not a berry.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from stbtools.batch import torch_threads
from stbtools.complete.geometric import fibonacci_sphere
from stbtools.config import Range, check_config
from stbtools.data import shipped_weights
from stbtools.errors import InputError
from stbtools.geometry import check_berry_cloud
from stbtools.io.atomic import atomic_write, open_regular
from stbtools.optional import require

WEIGHTS_FORMAT = "stbtools-posenet"
WEIGHTS_VERSION = 1
ENSEMBLE_FORMAT = "stbtools-posenet-ensemble"
"""An ensemble's file: ``members``, one state dict per network, every one of the same shape and
sharing one canonical shape (so that point i of every member is the same point of the berry)."""
ENSEMBLE_VERSION = 1
DEFAULT_WEIGHTS = shipped_weights()
MAX_WEIGHTS_BYTES = 1 << 30  # the shipped network is a few MiB; the widest trained one under 100
# Partials are centred on their centroid and divided by this, so that coordinates are about unit.
UNIT_M = 0.02


@dataclass(frozen=True)
class NetConfig:
    """Shape of the network; saved with the weights."""

    input_points: Annotated[int, Range(1, 100_000)] = 512
    """Points fed to the encoder (the published completion input size)."""
    shape_points: Annotated[int, Range(1, 1_000_000)] = 893
    """Points of the learned canonical shape, i.e. of every completed cloud: the published ground
    truth's size, at which completions are compared (docs/complete.md)."""
    width: Annotated[int, Range(1, 100_000)] = 256
    """Width of the global feature."""
    refine_steps: Annotated[int, Range(0, 100)] = 4
    """Refinement passes: each sees the partial in the berry frame of the previous estimate and
    corrects that pose, which a single global feature cannot place to a millimetre."""

    def __post_init__(self) -> None:
        check_config(self)


def resample(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count, 3): a seeded random subset of (n, 3) points, drawn with replacement when n < count."""
    rng = np.random.default_rng(seed)
    index = rng.choice(len(points), count, replace=len(points) < count)
    return points[np.sort(index)]


def build_network(config: NetConfig):
    """The torch module (imported here so that torch loads only for this method)."""
    torch = require("torch", "learn")
    nn = torch.nn

    def encoder_and_head(width: int) -> tuple:
        encoder = nn.Sequential(
            nn.Conv1d(3, 64, 1), nn.ReLU(), nn.Conv1d(64, 128, 1), nn.ReLU(), nn.Conv1d(128, width, 1)
        )
        head = nn.Sequential(nn.Linear(width, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, 9))
        nn.init.zeros_(head[-1].weight)
        with torch.no_grad():  # identity rotation, zero offset
            head[-1].bias.copy_(torch.tensor([1, 0, 0, 0, 1, 0, 0, 0, 0], dtype=torch.float32))
        return encoder, head

    # torch is imported at run time, so mypy cannot resolve nn.Module as a base class.
    module: Any = nn.Module

    class PoseNet(module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder, self.head = encoder_and_head(config.width)
            refiners = [encoder_and_head(config.width) for _ in range(config.refine_steps)]
            self.refine_encoders = nn.ModuleList([e for e, _ in refiners])
            self.refine_heads = nn.ModuleList([h for _, h in refiners])
            # Start from a spheroid 34 x 40 x 34 mm with its long axis along y, as berries hang.
            unit = fibonacci_sphere(config.shape_points)
            self.shape = nn.Parameter(torch.tensor(unit * np.array([0.85, 1.0, 0.85]), dtype=torch.float32))

        def poses(self, x):
            """(rotation (b, 3, 3), offset (b, 3)) after each pass; x: (b, n, 3) in units of UNIT_M
            about the partial's centroid."""
            out = self.head(self.encoder(x.transpose(1, 2)).max(dim=2).values)
            rotation, offset = _rotation_6d(out[:, :6], torch), out[:, 6:]
            estimates = [(rotation, offset)]
            for encoder, head in zip(self.refine_encoders, self.refine_heads):
                local = (x - offset[:, None]) @ rotation  # the partial in the current berry frame
                out = head(encoder(local.transpose(1, 2)).max(dim=2).values)
                offset = offset + (rotation @ out[:, 6:, None])[..., 0]
                rotation = rotation @ _rotation_6d(out[:, :6], torch)
                estimates.append((rotation, offset))
            return estimates

        def forward(self, x):
            rotation, offset = self.poses(x)[-1]  # only the last pass's pose is the completion
            return self.shape @ rotation.transpose(1, 2) + offset[:, None]

    return PoseNet()


def build_ensemble(members: list):
    """A module of pose networks that share their canonical shape, called as one: ``poses(x)[-1]``
    and ``forward`` are the members' consensus pose (:func:`consensus_pose`) and the shared shape
    in it, so that code written for one network runs an ensemble unchanged; ``member_poses``
    gives every member's. The members run batched, one matrix product per layer for all of them
    (their weights stacked), not one after another. On one core of this shared machine (CPU time,
    5 members, batches of 8) that took 32.3 ms per berry against 34.0 for a loop over the members
    in the same run, and ``torch.func.vmap`` over ``functional_call`` of the stacked members 47.5
    against that loop's 32.1 in another: vmap's batched convolutions cost more than they save."""
    torch = require("torch", "learn")
    module: Any = torch.nn.Module

    def stacked(parts: list) -> list:
        """Per layer of one Sequential of every member (1x1 convolutions, linears and ReLUs): the
        members' weights (k, in, out) and biases (k, 1, out), or None for a ReLU."""
        layers: list = []
        for index, layer in enumerate(parts[0]):
            if isinstance(layer, torch.nn.ReLU):
                layers.append(None)
                continue
            weights = [part[index].weight.detach() for part in parts]
            biases = torch.stack([part[index].bias.detach() for part in parts])[:, None]
            layers.append((torch.stack([w.reshape(w.shape[0], -1).T for w in weights]), biases))
        return layers

    def run(layers: list, x):
        for layer in layers:  # x: (k, rows, in)
            x = torch.relu(x) if layer is None else torch.baddbmm(layer[1], x, layer[0])
        return x

    class Ensemble(module):
        def __init__(self) -> None:
            super().__init__()
            self.members = torch.nn.ModuleList(members)
            self.shape = torch.nn.Parameter(members[0].shape.detach().clone(), requires_grad=False)
            # (encoder, head) of each pass; the weights are copied, so train the members, not this
            self._passes = [(stacked([m.encoder for m in members]), stacked([m.head for m in members]))] + [
                (stacked([m.refine_encoders[p] for m in members]), stacked([m.refine_heads[p] for m in members]))
                for p in range(len(members[0].refine_heads))
            ]

        def member_poses(self, x):
            """(rotations (k, b, 3, 3), offsets (k, b, 3)): each member's final pose; x (b, n, 3)."""
            k, (b, n, _) = len(members), x.shape
            local = x.expand(k, b, n, 3)
            offset = torch.zeros(k, b, 3, dtype=x.dtype)
            rotation = torch.eye(3, dtype=x.dtype).expand(k, b, 3, 3)
            for p, (encoder, head) in enumerate(self._passes):
                feature = run(encoder, local.reshape(k, b * n, 3)).reshape(k, b, n, -1).max(dim=2).values
                out = run(head, feature).reshape(k * b, 9)
                turn, step = _rotation_6d(out[:, :6], torch).reshape(k, b, 3, 3), out[:, 6:].reshape(k, b, 3)
                offset = offset + (rotation @ step[..., None])[..., 0]  # as PoseNet.poses, the first pass from zero
                rotation = rotation @ turn
                if p + 1 < len(self._passes):
                    local = (x - offset[:, :, None]) @ rotation
            return rotation, offset

        def poses(self, x):
            rotations, offsets = self.member_poses(x)
            return [consensus_pose(rotations, offsets, torch)]

        def forward(self, x):
            rotation, offset = self.poses(x)[-1]
            return self.shape @ rotation.transpose(1, 2) + offset[:, None]

    return Ensemble()


def consensus_pose(rotations, offsets, torch):
    """The members' consensus of (k, b, 3, 3) rotations and (k, b, 3) offsets: the chordal mean
    rotation (the mean matrix projected onto the rotations by SVD, the rotation nearest it in the
    Frobenius norm) and the mean offset."""
    u, _, vt = torch.linalg.svd(rotations.mean(dim=0))
    flip = torch.ones_like(u[..., 0])
    flip[:, 2] = torch.sign(torch.linalg.det(u @ vt))  # a rotation, not a reflection
    return (u * flip[:, None]) @ vt, offsets.mean(dim=0)


def is_ensemble(network) -> bool:
    """Whether a loaded network is an ensemble (:func:`build_ensemble`)."""
    return hasattr(network, "member_poses")


def _rotation_6d(x, torch):
    """(b, 3, 3) rotations from the continuous 6-D representation (Zhou et al. 2019)."""
    a = torch.nn.functional.normalize(x[:, :3], dim=1)
    b = torch.nn.functional.normalize(x[:, 3:] - (a * x[:, 3:]).sum(1, keepdim=True) * a, dim=1)
    return torch.stack([a, b, torch.cross(a, b, dim=1)], dim=2)


def save_weights(path: Path, network, config: NetConfig, log: dict) -> None:
    """Write the weights with their format, version, network shape and training record."""
    torch = require("torch", "learn")
    state = {k: v.detach().cpu() for k, v in network.state_dict().items()}
    with atomic_write(path) as handle:
        torch.save(
            {
                "format": WEIGHTS_FORMAT,
                "version": WEIGHTS_VERSION,
                "config": asdict(config),
                "state_dict": state,
                "log": log,
            },
            handle,
        )


def save_ensemble(path: Path, networks: list, config: NetConfig, log: dict) -> None:
    """Write several networks of one shape as one ensemble file (:data:`ENSEMBLE_FORMAT`); they
    must share their canonical shape."""
    torch = require("torch", "learn")
    if any(not torch.equal(n.shape, networks[0].shape) for n in networks):
        raise InputError("ensemble members do not share one canonical shape")
    states = [{k: v.detach().cpu() for k, v in n.state_dict().items()} for n in networks]
    with atomic_write(path) as handle:
        torch.save(
            {
                "format": ENSEMBLE_FORMAT,
                "version": ENSEMBLE_VERSION,
                "config": asdict(config),
                "members": states,
                "log": log,
            },
            handle,
        )


def load_weights(path: str | Path = DEFAULT_WEIGHTS):
    """(network, config) from a weights file, one network or an ensemble (:func:`build_ensemble`);
    a corrupt file or one of another format or version raises InputError naming it."""
    torch = require("torch", "learn")
    torch.set_num_threads(torch_threads())  # one per worker unless told otherwise: see ExecutionConfig
    path = Path(path)
    if not path.exists():
        raise InputError("no such weights file", path)
    try:
        with open_regular(path, MAX_WEIGHTS_BYTES) as handle:
            blob = torch.load(handle, map_location="cpu", weights_only=True)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a damaged file
        raise InputError(f"not a readable weights file ({type(exc).__name__})", path) from None
    formats = {WEIGHTS_FORMAT: WEIGHTS_VERSION, ENSEMBLE_FORMAT: ENSEMBLE_VERSION}
    if not isinstance(blob, dict) or blob.get("format") not in formats:
        raise InputError(f"not {WEIGHTS_FORMAT} weights", path)
    if blob.get("version") != formats[blob["format"]]:
        raise InputError(
            f"{blob['format']} weights of version {blob.get('version')}; this stbtools reads version"
            f" {formats[blob['format']]}",
            path,
        )
    config = NetConfig(**blob["config"])
    ensemble = blob["format"] == ENSEMBLE_FORMAT
    states = blob.get("members") if ensemble else [blob.get("state_dict")]
    if not isinstance(states, list) or not states:
        raise InputError("an ensemble without members", path)
    networks = [build_network(config) for _ in states]
    for network, state in zip(networks, states):
        try:
            network.load_state_dict(state)
        except (RuntimeError, KeyError, TypeError, AttributeError) as exc:
            raise InputError(f"weights do not fit the network: {str(exc).splitlines()[0]}", path) from None
        network.eval()
    if not ensemble:
        return networks[0], config
    if any(not torch.equal(n.shape, networks[0].shape) for n in networks):
        raise InputError("ensemble members do not share one canonical shape", path)
    network = build_ensemble(networks)
    network.eval()
    return network, config


def weights_digest(path: Path = DEFAULT_WEIGHTS) -> str:
    """sha256 of a weights file (recorded in every completion's manifest)."""
    with open_regular(path, MAX_WEIGHTS_BYTES) as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


class Learned:
    """Completion by the pose network; ``weights`` defaults to the shipped file. Partials go
    through it ``batch_size`` at a time: batches of 8 run fastest on one core (4.0 to 4.4 ms per
    berry in runs on this shared machine, against 5.2 one at a time and 6.1 in batches of 64)."""

    name = "learned"

    def __init__(self, weights: str | Path = DEFAULT_WEIGHTS, batch_size: int = 8):
        self.weights = Path(weights)
        self.network, self.config = load_weights(weights)
        self.weights_sha256 = weights_digest(self.weights)
        self.batch_size = batch_size

    def provenance(self) -> dict[str, str]:
        return {"weights_sha256": self.weights_sha256}

    def complete(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        torch = require("torch", "learn")
        points = [check_berry_cloud(p) for p in partials]
        centres = [p.mean(axis=0) for p in points]
        inputs = np.stack([(resample(p, self.config.input_points) - c) / UNIT_M for p, c in zip(points, centres)])
        out = []
        with torch.no_grad():
            for start in range(0, len(inputs), self.batch_size):
                batch = torch.tensor(inputs[start : start + self.batch_size], dtype=torch.float32)
                out.extend(self.network(batch).numpy().astype(np.float64))
        return [shape * UNIT_M + c for shape, c in zip(out, centres)]
