"""WVF checkpoints: safetensors files written atomically, with their provenance.

``wvf.safetensors`` holds the network weights; its metadata holds the format
tag, the network config, the hidden symbol-to-attribute map, the pretraining
step count, seed and cerlla version.  :func:`load_wvf` checks all of it and
names what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from cerlla.domain.attributes import ATTRIBUTES
from cerlla.domain.expression import SYMBOLS, Expr
from cerlla.io import CheckpointError, atomic_save, file_digest, read_safetensors
from cerlla.wvf.compose import Basis, compose, goal_signature, symbol_basis
from cerlla.wvf.network import WVFNetwork

FORMAT = "cerlla-wvf-1"
WVF_FILE = "wvf.safetensors"


def default_wvf_dir() -> Path:
    """The checkpoint shipped inside the package (``cerlla/data/wvf``)."""
    return Path(str(resources.files("cerlla") / "data" / "wvf"))


def random_symbol_map(seed: int) -> dict[str, str]:
    """``{"Symbol_k": attribute}``: a seeded random permutation of the nine attributes."""
    order = np.random.default_rng(seed).permutation(len(ATTRIBUTES))
    return {SYMBOLS[k]: ATTRIBUTES[i] for k, i in enumerate(order)}


PROBE_ROOMS = 64
"""Rooms (first frames of seeded episodes) on which :meth:`WVF.goal_signature` reads values."""


@dataclass
class WVF:
    """A loaded world value function: the network and what the checkpoint says of it.

    ``basis`` is what composition needs (each symbol's goals, as the pretraining defined its basis
    task); ``symbol_map`` names each symbol's attribute and is for evaluation and display only:
    nothing that learns reads it.
    """

    network: WVFNetwork
    symbol_map: dict[str, str]
    pretrain_steps: int
    seed: int
    meta: dict
    sha256: str
    """SHA-256 (hex) of the checkpoint file: which WVFs a run learnt on."""
    basis: Basis = field(init=False)

    def __post_init__(self):
        self.basis = symbol_basis(self.symbol_map)
        self._probe: tuple[torch.Tensor, torch.Tensor] | None = None

    def q_values(self, frames: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 56, 56, 3) uint8`` -> ``(Q_min, Q_max)``, each ``(B, 18, 7)``."""
        return self.network.q_values(frames)

    def compose(self, tree: Expr, q_min: torch.Tensor, q_max: torch.Tensor) -> torch.Tensor:
        """The composed WVF of an expression over this WVF's symbols (or attribute names)."""
        return compose(tree, q_min, q_max, self.basis)

    def goal_signature(self, tree: Expr) -> int:
        """The goals the composed WVF of ``tree`` rewards, read off its values on
        ``PROBE_ROOMS`` seeded rooms (:func:`~cerlla.wvf.compose.goal_signature`): what a learner
        may know of an expression's meaning without the symbol map."""
        if self._probe is None:
            from cerlla.env.vector import PickUpVectorEnv

            frames = PickUpVectorEnv(PROBE_ROOMS).reset(seed=0)[0]["image"]
            with torch.no_grad():
                self._probe = self.q_values(frames)
        q_min, q_max = self._probe
        return goal_signature(self.compose(tree, q_min, q_max), q_min, q_max)

    @property
    def pretrain_config(self) -> dict:
        """The pretraining settings saved with the checkpoint (``{}`` if it holds none)."""
        return json.loads(self.meta.get("extra", "{}")).get("config", {})


def save_wvf(directory: str | Path, network: WVFNetwork, symbol_map: dict[str, str],
             pretrain_steps: int, seed: int, extra: dict | None = None) -> Path:
    from cerlla import __version__

    path = Path(directory) / WVF_FILE
    meta = {"format": FORMAT, "network": json.dumps(network.config), "symbol_map": json.dumps(symbol_map),
            "pretrain_steps": str(pretrain_steps), "seed": str(seed), "cerlla_version": __version__,
            "extra": json.dumps(extra or {})}
    atomic_save(dict(network.state_dict()), path, meta)
    return path


def wvf_file(directory: str | Path | None = None) -> Path:
    """The checkpoint file of a ``--wvf`` (a directory holding ``wvf.safetensors``, or the file
    itself; default: the shipped checkpoint)."""
    directory = Path(directory) if directory is not None else default_wvf_dir()
    return directory / WVF_FILE if directory.is_dir() or not directory.suffix else directory


def load_wvf(directory: str | Path | None = None) -> WVF:
    """Load ``wvf.safetensors`` from ``directory`` (default: the shipped checkpoint)."""
    path = wvf_file(directory)
    tensors, meta = read_safetensors(path)
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a cerlla WVF checkpoint (format {meta.get('format')!r}, "
                              f"expected {FORMAT!r})")
    try:
        network = WVFNetwork(**json.loads(meta["network"]))
        symbol_map = json.loads(meta["symbol_map"])
        steps, seed = int(meta["pretrain_steps"]), int(meta["seed"])
    except (KeyError, ValueError, TypeError) as err:
        raise CheckpointError(f"{path} has incomplete metadata: {err}") from err
    if sorted(symbol_map) != sorted(SYMBOLS) or sorted(symbol_map.values()) != sorted(ATTRIBUTES):
        raise CheckpointError(f"{path}: the symbol map is not a permutation of the nine attributes")
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise CheckpointError(f"{path}: the weights {name!r} hold NaN or infinite values; the checkpoint is "
                                  "damaged (pretrain it again, or use another --wvf)")
    try:
        network.load_state_dict(tensors)
    except RuntimeError as err:                        # torch's message: a header, then a line a problem
        problems = [line.strip() for line in str(err).splitlines()[1:] if line.strip()] or [str(err)]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise CheckpointError(f"{path} does not match the network it declares ({meta['network']}): "
                              f"{problems[0]}{more}") from err
    network.eval()
    return WVF(network, symbol_map, steps, seed, meta, file_digest(path))
