"""Action-chunk broker: one action per control step from chunks fetched over ``/act``.

The robot loop asks for one action each step; the broker calls ``/act`` only when its
current chunk is used up (or a sub-goal changed), like openpi's action-chunk broker.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from clients.client import ActResult, FocusClient


class ActionChunkBroker:
    def __init__(self, client: FocusClient, episode_id: str, **act_kwargs) -> None:
        self.client, self.episode_id, self.kw = client, episode_id, act_kwargs
        self._chunk: np.ndarray | None = None
        self._i = 0
        self.last: ActResult | None = None
        self.requests = 0

    @property
    def episode_done(self) -> bool:
        return bool(self.last is not None and self.last.episode_done)

    def action(self, step: int, observe: Callable[[], dict]) -> np.ndarray | None:
        """The action for ``step``; ``observe()`` is called only when a new chunk is needed.
        None once the episode is done."""
        if self.episode_done:
            return None
        if self._chunk is None or self._i >= len(self._chunk):
            self.last = self.client.act(self.episode_id, step, observe(), **self.kw)
            self.requests += 1
            if self.last.episode_done or len(self.last.actions) == 0:
                return None
            self._chunk, self._i = self.last.actions, 0
        a = self._chunk[self._i]
        self._i += 1
        return a

    def reset(self) -> None:
        self._chunk, self._i = None, 0
