"""Micro-batching for serving: calls from many threads (one per episode's request) gathered
into one call of a batched function, so concurrent episodes share one pass of the networks.

Opportunistic: a call never waits for company. The batch thread takes whatever calls are queued
when it is free; at low load each call runs alone at once, and under load the calls that arrived
while a batch was running form the next one (up to ``max_batch``). A batch that raises is run
again one call at a time, so one bad call fails alone."""

from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from typing import Callable, Generic, Sequence, TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")


class MicroBatcher(Generic[Item, Result]):
    def __init__(self, many: Callable[[Sequence[Item]], list[Result]], max_batch: int = 16, name: str = "batch") -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be at least 1")
        self.many, self.max_batch, self.name = many, max_batch, name
        self._q: queue.SimpleQueue[tuple[Item, Future]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start = threading.Lock()
        self.batches = 0          # batches run, and the calls in them (their ratio: the mean batch)
        self.calls = 0

    def __call__(self, item: Item) -> Result:
        fut: Future = Future()
        self._q.put((item, fut))
        if self._thread is None:
            with self._start:
                if self._thread is None:    # started on first use: no thread at import or construction
                    self._thread = threading.Thread(target=self._loop, name=f"{self.name}-batcher", daemon=True)
                    self._thread.start()
        return fut.result()

    def _loop(self) -> None:
        while True:
            batch = [self._q.get()]
            while len(batch) < self.max_batch:
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            self.batches += 1
            self.calls += len(batch)
            try:
                results = self.many([item for item, _ in batch])
                if len(results) != len(batch):
                    raise RuntimeError(f"{self.name}: {len(results)} results for {len(batch)} calls")
            except BaseException:  # noqa: BLE001 - each call alone, so that only the bad one fails
                for item, fut in batch:
                    try:
                        fut.set_result(self.many([item])[0])
                    except BaseException as exc:  # noqa: BLE001 - handed to its caller, never a hang
                        fut.set_exception(exc)
                continue
            for (_, fut), r in zip(batch, results):
                fut.set_result(r)

    @property
    def mean_batch(self) -> float:
        return self.calls / self.batches if self.batches else 0.0
