"""The UIO's designs on disk: made once per tool, configuration and axial force, then read.

Each design (:func:`flexserve.estimation.uio.design_uio`) is a pole placement that takes tens of
milliseconds: the daemon makes all of its axial-force grid before it streams, and replay makes the
ones a recording needs, at every run. A design is a pure function of the observer's beam
parameters, its configuration, the axial force, the code that computes it and the numpy and scipy
it runs on, so it is kept under ``$XDG_CACHE_HOME/flexserve/uio-designs`` (``~/.cache`` without
it), one ``.npz`` per design, named by a SHA-256 of all of those: the source of the modules that
compute it is part of the name, so a changed design code or library never reads an old design.

A directory that cannot be made or written, or a file that cannot be read, costs only the design
itself (counted in :attr:`DesignCache.errors`); files are written whole under a temporary name and
renamed, so two processes making the same design at once leave one complete file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import scipy

import flexserve.estimation.uio as uio_module
import flexserve.model.beam as beam_module
import flexserve.model.params as params_module
from flexserve.estimation.uio import UIOConfig, UIODesign, design_uio
from flexserve.model import BeamModel

#: bump to drop every stored design (the code's bytes are in the key already)
FORMAT = b"flexserve-uio-design-1"


def _length_prefixed(digest, *parts: bytes) -> None:  # noqa: ANN001 - a hashlib object (no public type)
    """Feed each part to ``digest`` after its length, so that no two lists of parts hash alike."""
    for part in parts:
        digest.update(len(part).to_bytes(8, "little") + part)


#: the part of every key that is the same for all designs: the format, the code and the libraries
_CODE_DIGEST = hashlib.sha256(FORMAT)
_length_prefixed(_CODE_DIGEST, *(Path(module.__file__).read_bytes() for module in (uio_module, beam_module, params_module)),
                 np.__version__.encode(), scipy.__version__.encode())


def default_directory() -> Path:
    """``$XDG_CACHE_HOME/flexserve/uio-designs``, ``~/.cache/flexserve/uio-designs`` without it."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "flexserve" / "uio-designs"


class DesignCache:
    """A :data:`~flexserve.estimation.uio.DesignMaker` that keeps :func:`design_uio`'s results in ``directory``.

    hits / misses / errors count designs read, made, and failed reads or writes (a failure only
    means the design is made, or not kept).
    """

    def __init__(self, directory: Path | None = None) -> None:
        self.directory = default_directory() if directory is None else Path(directory)
        self.hits = self.misses = self.errors = 0

    def __call__(self, model: BeamModel, config: UIOConfig, p_N: float) -> UIODesign:
        path = self.directory / f"{self.key(model, config, p_N)}.npz"
        try:
            with np.load(path, allow_pickle=False) as stored:
                design = UIODesign(**{f.name: _value(stored[f.name]) for f in dataclasses.fields(UIODesign)})
            self.hits += 1
            return design
        except (FileNotFoundError, NotADirectoryError):  # not made yet (or nowhere to keep it)
            pass
        except Exception:  # noqa: BLE001 - a damaged or foreign file: make the design again
            self.errors += 1
        design = design_uio(model, config, p_N)
        self.misses += 1
        self._store(path, design)
        return design

    @staticmethod
    def key(model: BeamModel, config: UIOConfig, p_N: float) -> str:
        """The SHA-256 (hex) of everything that determines the design (module docstring)."""
        digest = _CODE_DIGEST.copy()
        _length_prefixed(digest, repr(model.params).encode(), repr(config).encode(), repr(float(p_N)).encode())
        return digest.hexdigest()

    def _store(self, path: Path, design: UIODesign) -> None:
        temporary = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.directory, suffix=".tmp", delete=False) as file:
                temporary = Path(file.name)
                np.savez(file, **{f.name: getattr(design, f.name) for f in dataclasses.fields(UIODesign)})
            os.replace(temporary, path)
        except OSError:
            self.errors += 1
            if temporary is not None:
                temporary.unlink(missing_ok=True)


def _value(array: np.ndarray) -> np.ndarray | float | bool:
    """A stored field back as the design holds it: 0-d arrays are its scalars (p_N, discrete)."""
    return array.item() if array.ndim == 0 else array
