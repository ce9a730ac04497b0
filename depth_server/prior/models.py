"""Loaded model components kept for a worker's lifetime: one load per (weights, device, dtype).

A worker (a device thread of the local executor, or a Ray actor) solves job after job on the same device;
loading Marigold's UNet and VAE for each of them costs seconds to minutes. The components are read-only
during a solve (no gradients on their parameters, eval mode; each prior steps a scheduler of its own), so
jobs share them.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import torch

log = logging.getLogger("depth_server.models")


class ModelCache:
    """Marigold components by (weights, device, dtype); ``loads`` counts the loads this cache made."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loading: dict[tuple[str, str, str], threading.Lock] = {}
        self._models: dict[tuple[str, str, str], Any] = {}
        self.loads = 0

    def marigold(
        self,
        weights: str,
        device: torch.device,
        dtype: torch.dtype = torch.float32,
        empty_text_embedding: torch.Tensor | None = None,
    ) -> Any:
        """The :class:`~depth_server.prior.marigold.MarigoldComponents` of ``weights`` on ``device``, loaded on
        the first call for that key (a caller-supplied ``empty_text_embedding`` bypasses the cache)."""
        from depth_server.prior.marigold import load_marigold

        if empty_text_embedding is not None:
            return load_marigold(weights, device=device, dtype=dtype, empty_text_embedding=empty_text_embedding)
        key = (str(weights), str(torch.device(device)), str(dtype))
        with self._lock:
            if key in self._models:
                return self._models[key]
            loading = self._loading.setdefault(key, threading.Lock())
        with loading:  # two jobs asking at once: one loads, the other waits for it
            with self._lock:
                if key in self._models:
                    return self._models[key]
            start = time.perf_counter()
            components = load_marigold(weights, device=device, dtype=dtype)
            with self._lock:
                self._models[key] = components
                self.loads += 1
        log.info(
            "model loaded",
            extra={"fields": {"weights": key[0], "device": key[1], "seconds": round(time.perf_counter() - start, 2)}},
        )
        return components


PROCESS_MODELS = ModelCache()
"""The cache of this process, which its workers share: the local executor's device threads, or a Ray actor."""
