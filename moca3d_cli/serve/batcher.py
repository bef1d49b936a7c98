"""Dynamic batching: concurrent requests gathered into one backbone + head pass, on `model_threads` threads.

A request is *admitted* when it arrives (before its image is decoded): at most `max_queue` are
admitted at once, the next is refused (the server answers 503 with Retry-After). Decoded and checked,
it is queued for a model thread, which takes what is queued and, while other admitted requests are
still decoding, waits up to `wait_s` for them (a lone client is never kept waiting), up to
`max_images` images and `max_boxes` boxes per pass (the head's memory grows with its boxes). One pass
is one backbone call over the batch's images and one head call over all their boxes. Decoding and
letterboxing (OpenCV, uint8) happen in the request's own thread, so they overlap the model's pass
rather than queue behind it; the float normalisation runs batched on the model thread, because
torch ops in many request threads would each start a team of OpenMP threads and oversubscribe the
cores. With `model_threads` > 1, several batches run side by side on the one model copy (inference
changes no state; torch releases the GIL inside its ops): on a CPU, two single-threaded passes keep
two cores busier than one pass split over two OpenMP threads, whose per-op barriers stall whenever
a neighbour takes either core. A request that gave up (its timeout) before its batch started is
skipped.
"""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from contextlib import contextmanager

from ..predictor import ImageInput, Predictor


class Busy(Exception):
    """The bounded queue is full."""


class Batcher:
    def __init__(self, predictor: Predictor, max_images: int, max_boxes: int, wait_s: float, max_queue: int,
                 model_threads: int = 1):
        self.predictor, self.max_images, self.max_boxes = predictor, max_images, max_boxes
        self.wait_s, self.max_queue = wait_s, max_queue
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._admitted = 0       # requests between arrival and answer
        self._unqueued = 0       # admitted, not yet taken into a batch (decoding, or queued)
        self.batches = 0         # passes run, and the images in them: the batching actually achieved
        self.images = 0
        self._threads = [threading.Thread(target=self._loop, name=f"moca3d-batcher-{i}", daemon=True)
                         for i in range(model_threads)]
        for t in self._threads:
            t.start()

    @contextmanager
    def admit(self):
        """A place in the bounded queue for one request, for as long as it is being answered."""
        with self._lock:
            if self._admitted >= self.max_queue:
                raise Busy()
            self._admitted += 1
            self._unqueued += 1
        taken = [False]
        try:
            yield taken
        finally:
            with self._lock:
                self._admitted -= 1
                if not taken[0]:        # refused before it reached the model thread
                    self._unqueued -= 1

    def submit(self, item: ImageInput, taken: list) -> Future:
        """Queue one checked image (its letterbox made: `ImageInput.boxed`); the future gets its post-processed
        dict (`Predictor.run`)."""
        future: Future = Future()
        taken[0] = True
        self._queue.put((item, future))
        return future

    def close(self) -> None:
        """Finish the batches in hand and stop the threads (the server drains requests before this)."""
        self._queue.put(None)           # each thread passes it on to the next as it stops
        for t in self._threads:
            t.join()

    def _gather(self, first) -> tuple[list, tuple | None]:
        """-> the batch that starts with `first`, and the entry that did not fit it (the next batch's first)."""
        batch, boxes, deadline = [first], len(first[0].boxes_px), time.monotonic() + self.wait_s
        held = None
        while len(batch) < self.max_images:
            with self._lock:
                others_decoding = self._unqueued > len(batch)
            remaining = deadline - time.monotonic() if others_decoding else 0.0
            try:
                entry = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if entry is None:       # close() arrived while gathering: finish this batch, then stop
                self._queue.put(None)
                break
            if boxes + len(entry[0].boxes_px) > self.max_boxes:
                held = entry
                break
            batch.append(entry)
            boxes += len(entry[0].boxes_px)
        with self._lock:
            self._unqueued -= len(batch)
        return batch, held

    def _run(self, items: list[ImageInput]) -> list[dict]:
        return [dec for dec, _ in self.predictor.run(items)]

    def _loop(self) -> None:
        held = None
        while (first := held if held is not None else self._queue.get()) is not None:
            batch, held = self._gather(first)
            live = [entry for entry in batch if entry[1].set_running_or_notify_cancel()]
            if not live:
                continue
            try:
                outputs = self._run([item for item, _ in live])
            except Exception as exc:        # a failing pass fails its requests, never the server
                for _, fut in live:
                    fut.set_exception(exc)
                continue
            with self._lock:
                self.batches += 1
                self.images += len(live)
            for (_, fut), dec in zip(live, outputs, strict=True):
                fut.set_result(dec)
        self._queue.put(None)           # the next thread's stop
