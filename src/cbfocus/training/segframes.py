"""The segmenter's labelled frames: a zarr store of camera images and per-pixel object labels.

One frame is an RGB image (S, S, 3) uint8, its depth (S, S) uint16 in millimetres and a label map
(S, S) uint8: the vocabulary index + 1 of the object seen at each pixel, 0 where none of the
vocabulary's objects is (table, floor, robot, distractors). The vocabulary, the object names a
segmenter trained on the store knows, is fixed when the store is made. Each frame records where it
came from (skill, demonstration file and episode, the scene's seed, the step). Append-only and
resumable: :meth:`FrameStore.sources` lists the demonstrations already taken.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import zarr

FORMAT = "cbf-segframes-1"


class FrameStore:
    def __init__(self, path: str | os.PathLike, mode: str = "r", *, vocabulary: list[str] | None = None,
                 image_size: int | None = None) -> None:
        self.path = Path(path)
        exists = (self.path / "zarr.json").exists()
        if mode == "r" and not exists:
            raise FileNotFoundError(f"no frame store at {str(self.path)!r}")
        self.root = zarr.open_group(str(self.path), mode="r" if mode == "r" else "a")
        if not exists:
            if not vocabulary or image_size is None:
                raise ValueError("a new frame store needs its vocabulary and image size")
            if len(vocabulary) > 254 or len(set(vocabulary)) != len(vocabulary):
                raise ValueError("the vocabulary must be at most 254 distinct names")
            s = int(image_size)
            for name, shape, dtype in (("rgb", (0, s, s, 3), "uint8"), ("depth", (0, s, s), "uint16"),
                                       ("labels", (0, s, s), "uint8")):
                self.root.create_array(name, shape=shape, dtype=dtype, chunks=(64, *shape[1:]))
            self.root.attrs.update({"format": FORMAT, "vocabulary": list(vocabulary), "image_size": s,
                                    "frames": [], "sources": []})
        elif self.root.attrs.get("format") != FORMAT:
            raise ValueError(f"{str(self.path)!r} is not a {FORMAT} store")
        elif vocabulary is not None and list(vocabulary) != self.vocabulary:
            raise ValueError(f"{str(self.path)!r} holds the vocabulary {self.vocabulary}, not {list(vocabulary)}")

    @property
    def vocabulary(self) -> list[str]:
        return list(self.root.attrs["vocabulary"])

    @property
    def image_size(self) -> int:
        return int(self.root.attrs["image_size"])

    @property
    def frames(self) -> list[dict[str, Any]]:
        return list(self.root.attrs["frames"])

    @property
    def sources(self) -> set[tuple[str, int]]:
        """(demonstration file name, episode id) of every demonstration taken (frames or none)."""
        return {(str(f), int(e)) for f, e in self.root.attrs["sources"]}

    def __len__(self) -> int:
        return int(self.root["labels"].shape[0])

    def append(self, rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray, meta: list[dict[str, Any]],
               source: tuple[str, int]) -> None:
        """The frames of one demonstration (possibly none), then its source as taken."""
        n = len(meta)
        if not (len(rgb) == len(depth) == len(labels) == n):
            raise ValueError("rgb, depth, labels and meta must hold the same number of frames")
        if n:
            s = self.image_size
            if rgb.shape[1:] != (s, s, 3) or depth.shape[1:] != (s, s) or labels.shape[1:] != (s, s):
                raise ValueError(f"frames must be {s}x{s}")
            if int(labels.max()) > len(self.vocabulary):
                raise ValueError("a label beyond the vocabulary")
            for name, a in (("rgb", rgb), ("depth", depth), ("labels", labels)):
                arr = self.root[name]
                k = arr.shape[0]
                arr.resize((k + n, *arr.shape[1:]))
                arr[k:k + n] = a
        a = self.root.attrs
        a.update({"frames": list(a["frames"]) + list(meta), "sources": list(a["sources"]) + [list(source)]})

    def read(self, rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.asarray(rows, np.int64)
        return tuple(np.asarray(self.root[k].oindex[rows]) for k in ("rgb", "depth", "labels"))  # type: ignore[return-value]

    def load(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every frame in memory (a few thousand 128x128 frames: about 100 KB each)."""
        return tuple(np.asarray(self.root[k][:]) for k in ("rgb", "depth", "labels"))  # type: ignore[return-value]
