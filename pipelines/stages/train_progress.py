"""The progress line of a regressor training (the train stage's driver, fine-tuning):

``[train regressor] 120/800 (15%) 1.52 steps/s ETA 447s, epoch 3/20, loss 0.512, 12.2 samples/s``

steps done of all epochs, then steps/s and the ETA measured from the first point this invocation saw (so
neither Ray's start-up nor a resumed run's earlier steps count), the epoch, rank 0's loss averaged over
the steps since its previous point and the samples/s of all ranks together. It is fed with the metrics
rank 0 logs every ``train.log_every_steps`` (:func:`pipelines.stages.train.train_worker`'s
``log_metrics``) and rendered by :class:`marepo.logs.Progress`, as the map and generate stages' unit
counts are: a bar on a terminal, one line every ``interval_s`` seconds otherwise.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from marepo.logs import Progress


class TrainProgress:
    """Progress of ``epochs`` epochs of ``steps_per_epoch`` steps."""

    def __init__(self, label: str, steps_per_epoch: int, epochs: int, logger: logging.Logger,
                 interval_s: float = 10.0):
        self.label, self.steps_per_epoch, self.epochs = label, steps_per_epoch, epochs
        self._logger, self._interval_s = logger, interval_s
        self._bar: Progress | None = None  # made at the first point: the rate counts from there

    @property
    def step(self) -> int:
        """The last step seen (0 before the first point)."""
        return self._bar.n if self._bar is not None else 0

    def observe(self, metrics: Mapping[str, float], step: int) -> None:
        """Rank 0's metrics at global ``step`` (steps done). A point without a training loss (validation)
        or not past the last one seen is ignored."""
        if "train_loss" not in metrics or step <= self.step:
            return
        epoch = min((step - 1) // self.steps_per_epoch + 1, self.epochs)
        parts = [f"epoch {epoch}/{self.epochs}", f"loss {metrics['train_loss']:.4g}"]
        if metrics.get("samples_per_s") is not None:
            parts.append(f"{metrics['samples_per_s']:.1f} samples/s")
        if self._bar is None:
            self._bar = Progress(self.label, self.steps_per_epoch * self.epochs, self._logger,
                                 interval_s=self._interval_s, initial=step, unit="steps")
            self._bar.set_postfix(", ".join(parts))
            self._bar.update(0)  # the final line at once if this first point is already the last step
            return
        self._bar.set_postfix(", ".join(parts))
        self._bar.update(step - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "TrainProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
