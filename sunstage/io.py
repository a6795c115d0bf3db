"""File output at the edges: every write goes to a temporary file first, then replaces."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np


def publish(temporary: str | Path, path: Path) -> None:
    """Move a finished temporary file over ``path`` with the permissions a plain ``open``
    would give (``mkstemp`` creates files readable by their owner only)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temporary, 0o666 & ~umask)
    os.replace(temporary, path)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            file.write(data)
        publish(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    _atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: Path, data: object) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write named arrays as an uncompressed ``.npz`` file, atomically."""
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    _atomic_write_bytes(path, buffer.getvalue())


def write_png(path: Path, srgb: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` sRGB image with values in ``[0, 1]`` as an 8-bit PNG, atomically."""
    image = np.clip(np.asarray(srgb, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    _atomic_write_bytes(path, encoded.tobytes())


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Write an ``(H, W)`` uint8 mask (255 skin, 128 ignore, 0 background) as a PNG, atomically."""
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(mask, np.uint8))
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    _atomic_write_bytes(path, encoded.tobytes())


def write_bytes_from_figure(path: Path, figure) -> None:
    """Write a matplotlib ``figure`` as a PNG, atomically."""
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    _atomic_write_bytes(path, buffer.getvalue())
