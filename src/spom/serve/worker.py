"""One thread runs the model; concurrent pair predictions are micro-batched into one forward.

Requests arrive on the event loop, which must never block on the model: each becomes a job on
a queue, answered through a future. The worker takes the first job, then, for up to `wait_ms`,
any further pair jobs (to `max_batch`), and runs them as one `predict_many` (backbones and
decoder see one batch). Stream jobs (open a stream, push a frame) run one by one on the same
thread, so the model is only ever used from one thread.
"""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np


@dataclass
class _Pair:
    instruction: str
    before: np.ndarray
    after: np.ndarray
    future: Future = field(default_factory=Future)


@dataclass
class _Call:
    fn: object
    future: Future = field(default_factory=Future)


_STOP = object()


class ModelWorker:
    def __init__(self, predictor, max_batch: int = 16, wait_ms: float = 2.0, on_batch=None):
        self.predictor = predictor
        self.max_batch, self.wait_s = max(1, int(max_batch)), max(0.0, wait_ms) / 1000.0
        self.on_batch = on_batch  # called with each batch's size (metrics)
        self._jobs: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="spom-model", daemon=True)
        self._thread.start()

    def pair(self, instruction: str, before: np.ndarray, after: np.ndarray) -> Future:
        """A future of P(success) for one pair."""
        job = _Pair(instruction, before, after)
        self._jobs.put(job)
        return job.future

    def call(self, fn) -> Future:
        """A future of fn() run on the model thread (streams)."""
        job = _Call(fn)
        self._jobs.put(job)
        return job.future

    def stop(self) -> None:
        """Finish the queued jobs, then end the thread."""
        self._jobs.put(_STOP)
        self._thread.join()

    def _loop(self) -> None:
        pending = None
        while True:
            job = pending if pending is not None else self._jobs.get()
            pending = None
            if job is _STOP:
                return
            if isinstance(job, _Call):
                _run(job.future, job.fn)
                continue
            batch, deadline = [job], time.monotonic() + self.wait_s
            while len(batch) < self.max_batch:
                try:
                    nxt = self._jobs.get(timeout=max(0.0, deadline - time.monotonic())) if self.wait_s \
                        else self._jobs.get_nowait()
                except queue.Empty:
                    break
                if not isinstance(nxt, _Pair):
                    pending = nxt  # a stream job or stop: after this batch
                    break
                batch.append(nxt)
            self._run_batch(batch)

    def _run_batch(self, batch: list[_Pair]) -> None:
        if self.on_batch is not None:
            self.on_batch(len(batch))
        try:
            probs = self._predict(batch)
        except Exception as e:
            if len(batch) == 1:
                batch[0].future.set_exception(e)
                return
            for j in batch:  # one bad request must not fail the others: each alone
                _run(j.future, lambda j=j: self._predict([j])[0])
            return
        for j, p in zip(batch, probs):
            j.future.set_result(p)

    def _predict(self, batch: list[_Pair]) -> list[float]:
        probs = self.predictor.predict_many([j.instruction for j in batch], [j.before for j in batch],
                                            [j.after for j in batch])
        return [float(p) for p in probs]


def _run(future: Future, fn) -> None:
    try:
        future.set_result(fn())
    except BaseException as e:  # handed to the request that asked, which answers with it
        future.set_exception(e)
