"""The models on both databases: UTC datetimes, JSON columns, cascades and constraints."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC

import pytest
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from app.db.models import (
    ApiToken,
    DemoSession,
    DeploymentRun,
    Episode,
    EpisodeStatus,
    Rollout,
    Task,
)
from app.db.session import Database, upgrade_database


@pytest.fixture()
def db(db_url: str) -> Iterator[Database]:
    upgrade_database(db_url)
    database = Database(db_url)
    yield database
    database.dispose()


def test_round_trip_keeps_utc_times_and_json(db: Database) -> None:
    with db.session() as s:
        task = Task(name="grape", description="pick a grape")
        s.add(task)
        s.flush()
        sess = DemoSession(name="s1", task_id=task.id)
        s.add(sess)
        s.flush()
        ep = Episode(session_id=sess.id, index=1, stream_stats={"tactile": {"count": 250, "rate_hz": 25.0}})
        s.add(ep)
        s.flush()
        ep_id = ep.id
    with db.session() as s:
        got = s.get(Episode, ep_id)
        assert got is not None
        assert got.status == EpisodeStatus.recording
        assert got.started_at.tzinfo is not None and got.started_at.utcoffset() == UTC.utcoffset(None)
        assert got.stream_stats == {"tactile": {"count": 250, "rate_hz": 25.0}}
        assert got.session.task.name == "grape"


def test_episode_index_is_unique_per_session_and_cascades(db: Database) -> None:
    with db.session() as s:
        task = Task(name="plant")
        s.add(task)
        s.flush()
        sess = DemoSession(name="s", task_id=task.id)
        s.add(sess)
        s.flush()
        s.add(Episode(session_id=sess.id, index=1))
        sid = sess.id
    with pytest.raises(IntegrityError), db.session() as s:
        s.add(Episode(session_id=sid, index=1))
    with db.session() as s:
        s.delete(s.get(DemoSession, sid))
    with db.session() as s:
        assert s.scalars(select(Episode)).all() == []


def test_rollout_outcome_prefers_the_manual_label(db: Database) -> None:
    with db.session() as s:
        run = DeploymentRun(name="r", task="screw", policy="expert", n_rollouts=2)
        s.add(run)
        s.flush()
        s.add(Rollout(run_id=run.id, index=0, outcome_auto="failure", force_trace=[-0.1, -1.5, -2.0], w1_n=0.7))
        rid = run.id
    with db.session() as s:
        r = s.scalars(select(Rollout).where(Rollout.run_id == rid)).one()
        assert r.outcome == "failure"
        r.outcome_manual = "success"
    with db.session() as s:
        r = s.scalars(select(Rollout).where(Rollout.run_id == rid)).one()
        assert r.outcome == "success" and r.force_trace == [-0.1, -1.5, -2.0]


def test_token_hash_is_unique(db: Database) -> None:
    with db.session() as s:
        s.add(ApiToken(name="a", token_hash="0" * 64, prefix="farm_x"))
    with pytest.raises(IntegrityError), db.session() as s:
        s.add(ApiToken(name="b", token_hash="0" * 64, prefix="farm_y"))
