"""Training checkpoints of running stages, kept in the artifact store (so any machine's worker can resume
them) and named by the stage row, which only ever points at the newest one.

A save names its blob on the row as the stage's stray checkpoint before writing it, then points the
row at it (the replaced checkpoint becoming the stray), then deletes the replaced one. So wherever a
worker is killed inside a save, every checkpoint blob that may exist is named by the row, and the
stage's next attempt (``drop_stray``) or its discard deletes the one it does not resume from."""

from __future__ import annotations

import io
import logging
import time
from typing import Any

import torch
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.core.errors import registry_unreachable
from service.registry import stages
from service.store import ArtifactNotFound, ArtifactStore, content_key

log = logging.getLogger("clare.worker.checkpoints")


class StoredCheckpoint:
    """A clare.finetune.TrainingCheckpoint for one stage: saves at most every ``interval_s``."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        store: ArtifactStore,
        stage_id: int,
        key: str | None,
        interval_s: float,
    ) -> None:
        self.sessions = sessions
        self.store = store
        self.stage_id = stage_id
        self.key = key
        self.interval_s = interval_s
        self._last = time.monotonic()
        self.resumed_from: int | None = None

    def due(self, step: int) -> bool:
        return time.monotonic() - self._last >= self.interval_s

    def load(self) -> dict[str, Any] | None:
        if self.key is None:
            return None
        try:
            # On the CPU first: a stage a GPU worker began may be resumed on a CPU worker, and back.
            state = torch.load(io.BytesIO(self.store.get(self.key)), map_location="cpu", weights_only=True)
        except (ArtifactNotFound, RuntimeError, ValueError, EOFError) as error:
            log.warning(
                "stage %s: checkpoint %s unusable (%s); starting over", self.stage_id, self.key, error
            )
            return None
        self.resumed_from = int(state.get("step", 0))
        log.info("stage %s: resuming adapter training after step %s", self.stage_id, self.resumed_from)
        return state

    def save(self, state: dict[str, Any]) -> None:
        buffer = io.BytesIO()
        torch.save(state, buffer)
        data = buffer.getvalue()
        key = content_key(data)
        try:
            with self.sessions() as session:
                running = stages.intend_checkpoint(session, self.stage_id, key)
                session.commit()
            if not running:  # the stage left running (cancelled); nobody will resume it
                return
            self.store.put_bytes(data)
            with self.sessions() as session:
                recorded = stages.keep_checkpoint(session, self.stage_id, key)
                session.commit()
        except SQLAlchemyError as error:
            if not registry_unreachable(error):
                raise
            # Training goes on; the newest recorded checkpoint stays the one to resume from, and a blob
            # written for this save is deleted (the row names it as stray if the registry took that).
            log.warning(
                "stage %s: checkpoint not recorded (registry unreachable); next one later", self.stage_id
            )
            if key != self.key:
                self.store.delete(key)
            self._last = time.monotonic()
            return
        if not recorded:
            self.store.delete(key)
            return
        previous, self.key = self.key, key
        if previous is not None and previous != key:
            self.store.delete(previous)
        self._last = time.monotonic()

    def drop_stray(self, stray: str | None) -> None:
        """Before a new attempt trains: delete the stray checkpoint ``stray`` (the row's) that a killed
        attempt may have left, unless it is the one to resume from."""
        if stray is None:
            return
        if stray != self.key:
            self.store.delete(stray)
        with self.sessions() as session:
            stages.clear_stray(session, self.stage_id, stray)
            session.commit()

    def discard(self) -> None:
        """Once the stage is published, failed or cancelled: drop its checkpoint blobs and the row's
        pointers to them."""
        with self.sessions() as session:
            resume, stray = stages.checkpoint_blobs(session, self.stage_id)
            stages.forget_checkpoint(session, self.stage_id)
            session.commit()
        for key in {key for key in (self.key, resume, stray) if key is not None}:
            self.store.delete(key)
        self.key = None
