"""The latest-wins worker: one thread, a waiting job replaced by a newer one."""

import threading

import pytest

from bonescaffold.app.worker import LatestWins

#: every wait is bounded by this (s); events make the tests fast when the worker is right
WAIT = 2.0


@pytest.fixture
def worker():
    errors: list[BaseException] = []
    w = LatestWins(on_error=errors.append)
    w.errors = errors
    yield w
    w.stop(timeout=WAIT)


def blocking_job(log: list, name: str, started: threading.Event, release: threading.Event):
    def job(superseded):
        log.append(name)
        started.set()
        assert release.wait(WAIT)

    return job


def test_jobs_run_in_order_on_one_thread(worker):
    ran: list[tuple[int, int]] = []
    for i in range(5):
        worker.submit(lambda superseded, i=i: ran.append((i, threading.get_ident())))
        assert worker.idle(WAIT)
    assert [i for i, _ in ran] == [0, 1, 2, 3, 4]
    threads = {t for _, t in ran}
    assert len(threads) == 1
    assert threading.get_ident() not in threads
    assert worker.done == 5
    assert worker.dropped == 0
    assert worker.errors == []


def test_tickets_increase(worker):
    t1 = worker.submit(lambda s: None)
    t2 = worker.submit(lambda s: None)
    assert t2 == t1 + 1
    assert worker.idle(WAIT)


def test_a_waiting_job_is_replaced_by_the_newest(worker):
    log: list[str] = []
    started, release = threading.Event(), threading.Event()
    worker.submit(blocking_job(log, "first", started, release))
    assert started.wait(WAIT)
    for name in ("second", "third", "fourth"):
        worker.submit(lambda s, name=name: log.append(name))
    assert not worker.idle(0.01)  # the first job still runs
    release.set()
    assert worker.idle(WAIT)
    assert log == ["first", "fourth"]
    assert worker.dropped == 2
    assert worker.done == 2


def test_superseded_turns_true_when_a_newer_job_waits(worker):
    seen: list[bool] = []
    started, submitted = threading.Event(), threading.Event()

    def job(superseded):
        seen.append(superseded())
        started.set()
        assert submitted.wait(WAIT)
        seen.append(superseded())

    worker.submit(job)
    assert started.wait(WAIT)
    worker.submit(lambda s: seen.append(s()))
    submitted.set()
    assert worker.idle(WAIT)
    # False at first, True once the second job waits, False again inside the second job
    assert seen == [False, True, False]


def test_a_job_that_stops_when_superseded(worker):
    steps: list[int] = []
    started = threading.Event()

    def long_job(superseded):
        started.set()
        for i in range(1500):
            if superseded():
                return
            steps.append(i)
            threading.Event().wait(0.001)

    worker.submit(long_job)
    assert started.wait(WAIT)
    worker.submit(lambda s: None)
    assert worker.idle(WAIT)
    assert len(steps) < 1500
    assert worker.done == 2


def test_an_exception_goes_to_on_error_and_the_worker_keeps_running(worker):
    boom = ValueError("boom")

    def bad(superseded):
        raise boom

    worker.submit(bad)
    assert worker.idle(WAIT)
    assert worker.errors == [boom]
    ran = threading.Event()
    worker.submit(lambda s: ran.set())
    assert ran.wait(WAIT)
    assert worker.idle(WAIT)
    assert worker.done == 2
    assert worker.errors == [boom]


def test_an_exception_without_on_error_is_swallowed():
    w = LatestWins()
    try:
        w.submit(lambda s: 1 / 0)
        assert w.idle(WAIT)
        ran = threading.Event()
        w.submit(lambda s: ran.set())
        assert ran.wait(WAIT)
        assert w.done == 2
    finally:
        w.stop(timeout=WAIT)


def test_stop_ends_the_thread():
    w = LatestWins()
    assert w._thread.is_alive()
    w.stop(timeout=WAIT)
    assert not w._thread.is_alive()


def test_stop_during_a_job_supersedes_it_and_drops_the_waiting_one():
    w = LatestWins()
    started = threading.Event()
    seen: list[str] = []

    def job(superseded):
        started.set()
        for _ in range(1500):
            if superseded():
                seen.append("stopped")
                return
            threading.Event().wait(0.001)
        seen.append("ran out")

    w.submit(job)
    assert started.wait(WAIT)
    w.submit(lambda s: seen.append("waiting job"))
    w.stop(timeout=WAIT)
    assert not w._thread.is_alive()
    assert seen == ["stopped"]
