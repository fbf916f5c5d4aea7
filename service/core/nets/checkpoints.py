"""Strict, explained loading of network checkpoints: ours and the officially released files.

The reference code loads with ``strict=False``, which silently ignores missing and unexpected keys; a wrapped or
mislabelled file then "loads" with nothing in it. Here every key and shape is checked and any difference raises a
:class:`CheckpointError` whose message lists the missing, unexpected and mismatched keys. Files are read with
``torch.load(..., weights_only=True)``, so nothing is unpickled beyond tensors and plain containers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from service.core.checksums import sha256_file

# Wrapper keys some training scripts use around the state_dict; unwrapped explicitly and reported.
_WRAPPER_KEYS = ("state_dict", "model_state_dict", "model")


class CheckpointError(ValueError):
    """A checkpoint that does not match the network layout; the message lists every difference."""

    def __init__(self, message: str, *, missing: Sequence[str] = (), unexpected: Sequence[str] = (),
                 mismatched: Sequence[tuple[str, tuple[int, ...], tuple[int, ...]]] = ()) -> None:
        super().__init__(message)
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mismatched = list(mismatched)


@dataclass
class LoadReport:
    """What a strict load did: how many tensors, and which keys were deliberately ignored or renamed."""

    source: str
    n_tensors: int
    ignored: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def read_state_dict(source: str | Path | Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Read a state_dict from a path (weights_only) or take a mapping; unwrap a single known wrapper key."""
    notes: list[str] = []
    if isinstance(source, (str, Path)):
        try:
            obj = torch.load(str(source), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as exc:  # pickle errors, truncated files, non-weights content
            raise CheckpointError(f"cannot read checkpoint {source}: {exc}") from exc
    else:
        obj = source
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint is a {type(obj).__name__}, not a state_dict mapping")
    for key in _WRAPPER_KEYS:
        if key in obj and isinstance(obj[key], Mapping) and not isinstance(obj[key], torch.Tensor):
            notes.append(f"unwrapped the {key!r} entry")
            obj = obj[key]
            break
    state: dict[str, torch.Tensor] = {}
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"checkpoint entries that are not tensors: {sorted(bad)[:20]}")
    state = dict(obj)
    if state and all(k.startswith("module.") for k in state):
        notes.append("stripped the DataParallel 'module.' prefix")
        state = {k[len("module."):]: v for k, v in state.items()}
    return state, notes


def load_strict(module: nn.Module, source: str | Path | Mapping[str, torch.Tensor], *,
                ignore_prefixes: Sequence[str] = ()) -> LoadReport:
    """Load ``source`` into ``module`` after checking every key and shape; raise CheckpointError on any mismatch.

    ``ignore_prefixes`` names keys that are known to ride along in official files and are not part of the network
    (e.g. RefineNet's attached MANO layer ``rhm_train.``); they are dropped and listed in the report, never silently.
    """
    state, notes = read_state_dict(source)
    ignored = sorted(k for k in state if any(k.startswith(p) for p in ignore_prefixes))
    state = {k: v for k, v in state.items() if k not in set(ignored)}
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [(k, tuple(state[k].shape), tuple(expected[k].shape))
                  for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or mismatched:
        name = type(module).__name__
        lines = [f"checkpoint does not match the {name} layout ({len(expected)} keys expected, {len(state)} given):"]
        if missing:
            lines.append(f"  missing ({len(missing)}): " + ", ".join(missing))
        if unexpected:
            lines.append(f"  unexpected ({len(unexpected)}): " + ", ".join(unexpected))
        for k, got, want in mismatched:
            lines.append(f"  shape mismatch: {k}: checkpoint {list(got)} vs network {list(want)}")
        raise CheckpointError("\n".join(lines), missing=missing, unexpected=unexpected, mismatched=mismatched)
    nonfinite = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if nonfinite:
        raise CheckpointError(f"checkpoint has non-finite values in: {', '.join(nonfinite)}")
    module.load_state_dict(state, strict=True)
    src = str(source) if isinstance(source, (str, Path)) else "<state_dict>"
    return LoadReport(source=src, n_tensors=len(state), ignored=ignored, notes=notes)


def save_checkpoint(module: nn.Module, path: str | Path, *, half: bool = True) -> str:
    """Write ``module``'s state_dict exactly as the released files are (a plain mapping of CPU tensors, no wrapper,
    no ``module.`` prefix), so ours and the official ones load the same way; returns the file's sha256.

    ``half`` stores floating-point tensors as float16 (half the bytes; ``load_strict`` casts them back into the
    module's float32 parameters). Eval figures on a model card must be measured on the reloaded file.
    """
    state = {k: (v.detach().cpu().half() if half and v.is_floating_point() else v.detach().cpu()).clone()
             for k, v in module.state_dict().items()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, str(path))
    return sha256_file(path)
