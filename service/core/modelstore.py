"""Model files: ``<root>/<version>.npz`` holding W, the feature scale and the descriptor.

Never pickled. ``descriptor`` (the key of the descriptor the model was trained on) was added
without a new layout version: a file written before it holds a VGPD model, read as ``vgpd@1``.

A file is written to a temporary name in the same folder, flushed with ``fsync`` and renamed, so
a reader (an API replica loading the newly active model) sees the whole file or none.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.core.blobstore import remove_old_files
from service.core.fsutil import AtomicFile

__all__ = ["FORMAT_VERSION", "LEGACY_DESCRIPTOR", "ModelFileError", "ModelStore", "StoredModel"]

#: Layout version written into every file, checked on load.
FORMAT_VERSION = 1
#: Descriptor of a file that names none (written before descriptors had names).
LEGACY_DESCRIPTOR = "vgpd@1"


class ModelFileError(ValueError):
    """A model file is missing, truncated or not in the expected layout."""


@dataclass(frozen=True, eq=False)
class StoredModel:
    """The arrays of a trained metric.

    Attributes
    ----------
    components : ndarray of shape (n_components, n_features)
        W transposed; embed with ``(vector * feature_scale) @ components.T``.
    feature_scale : ndarray of shape (n_features,)
        Per-feature normalisation factor applied to the raw descriptor vector.
    params : dict
        The training parameters (JSON-compatible).
    descriptor : str
        Key of the descriptor the model was trained on (``"vgpd@1"``, ``"motion@1"``).
    """

    components: np.ndarray
    feature_scale: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)
    descriptor: str = LEGACY_DESCRIPTOR

    def transform(self, vgpd: np.ndarray) -> np.ndarray:
        """Embed raw descriptor vectors.

        Parameters
        ----------
        vgpd : ndarray of shape (n_clips, n_features) or (n_features,)
            Raw vectors of :attr:`descriptor`.

        Returns
        -------
        ndarray of shape (n_clips, n_components) or (n_components,)
            The embedded vectors; Euclidean distance there is the learned distance.
        """
        return (np.asarray(vgpd, dtype=np.float64) * self.feature_scale) @ self.components.T


class ModelStore:
    """Folder of model files.

    Parameters
    ----------
    root : str or Path
        ``$KINEMETRIC_DATA_DIR/models``; created when missing.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, version: int) -> Path:
        """Return the file of model ``version``."""
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise ValueError(f"model version must be an integer >= 1, got {version!r}")
        return self.root / f"{version}.npz"

    def exists(self, version: int) -> bool:
        """Whether the file of model ``version`` is stored."""
        return self.path(version).is_file()

    def save(
        self,
        version: int,
        *,
        components: np.ndarray,
        feature_scale: np.ndarray,
        descriptor: str,
        params: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write the file of model ``version`` atomically and return its path.

        Parameters
        ----------
        version : int
            Model version (1, 2, …).
        components : ndarray of shape (n_components, n_features)
            Learned projection.
        feature_scale : ndarray of shape (n_features,)
            Normalisation factor per feature.
        descriptor : str
            Key of the descriptor the model was trained on.
        params : mapping, optional
            JSON-compatible training parameters, stored as JSON text.

        Returns
        -------
        Path
            The final file.
        """
        components = np.asarray(components, dtype=np.float64)
        feature_scale = np.asarray(feature_scale, dtype=np.float64)
        if components.ndim != 2 or feature_scale.shape != (components.shape[1],):
            raise ValueError(
                f"components of shape {components.shape} and feature_scale of shape "
                f"{feature_scale.shape} do not fit (expected (n_components, n_features) and "
                "(n_features,))"
            )
        params_json = json.dumps(dict(params or {}), sort_keys=True, default=_json_default)
        final = self.path(version)
        with AtomicFile(self.root, prefix=f".{version}-", suffix=".npz") as tmp:
            np.savez(
                tmp.file,
                components=components,
                feature_scale=feature_scale,
                params_json=np.array(params_json),
                descriptor=np.array(str(descriptor)),
                format_version=np.array(FORMAT_VERSION),
            )
            return tmp.commit(final, mode=0o644)

    def load(self, version_or_path: int | str | os.PathLike[str]) -> StoredModel:
        """Read a model file.

        Parameters
        ----------
        version_or_path : int or path
            A version in this store, or the path recorded in the model row.

        Returns
        -------
        StoredModel
            Its arrays and parameters.

        Raises
        ------
        ModelFileError
            When the file is missing or not a model file of this layout.
        """
        if isinstance(version_or_path, int):
            path = self.path(version_or_path)
        else:
            path = Path(version_or_path)
        try:
            with np.load(path, allow_pickle=False) as npz:
                fmt = int(npz["format_version"])
                if fmt != FORMAT_VERSION:
                    raise ModelFileError(f"{path}: model file format {fmt} is not supported")
                components = np.array(npz["components"], dtype=np.float64)
                feature_scale = np.array(npz["feature_scale"], dtype=np.float64)
                params = json.loads(str(npz["params_json"]))
                descriptor = str(npz["descriptor"]) if "descriptor" in npz else LEGACY_DESCRIPTOR
        except FileNotFoundError:
            raise ModelFileError(f"{path}: model file not found") from None
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            if isinstance(exc, ModelFileError):
                raise
            raise ModelFileError(f"{path}: not a readable model file ({exc})") from exc
        return StoredModel(
            components=components,
            feature_scale=feature_scale,
            params=params,
            descriptor=descriptor,
        )

    def remove_stale_temporaries(
        self, older_than_s: float | None = None, *, now: float | None = None
    ) -> int:
        """Remove model files left half-written by a killed process; return how many.

        Parameters
        ----------
        older_than_s : float, optional
            Remove only temporaries not modified for this many seconds (a training process may
            be writing a younger one); without it every temporary goes.
        now : float, optional
            The current time as a Unix timestamp; default the clock.

        Returns
        -------
        int
            Temporaries removed.
        """
        return remove_old_files(self.root.glob(".[0-9]*-*.npz"), older_than_s, now=now)

    def delete(self, version: int) -> bool:
        """Remove the file of model ``version``; return whether it existed."""
        try:
            self.path(version).unlink()
        except FileNotFoundError:
            return False
        return True


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
