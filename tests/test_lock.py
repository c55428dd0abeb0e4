"""ResultsLock: one process at a time per results folder, checked with real processes (fork)."""

from __future__ import annotations

import multiprocessing as mp
import os
import shlex
import sys

import pytest

from viobench import lock as L
from viobench.lock import LOCK_NAME, ResultsLock, ResultsLockedError, read_holder

CTX = mp.get_context("fork")
pytestmark = pytest.mark.skipif(L.fcntl is None, reason="no fcntl: the lock is a no-op here")


def _hold(out, ready, release, released):
    """Child: take the lock, say so, hold it until told, mark the moment just before unlocking."""
    with ResultsLock(out, wait=False):
        ready.set()
        release.wait(30)
        released.value = 1


class Holder:
    """Another process holding the lock of `out`."""

    def __init__(self, out):
        self.ready, self.release, self.released = CTX.Event(), CTX.Event(), CTX.Value("i", 0)
        self.proc = CTX.Process(target=_hold, args=(out, self.ready, self.release, self.released))
        self.proc.start()
        assert self.ready.wait(30), "the holder never took the lock"

    def stop(self):
        self.release.set()
        self.proc.join(30)
        assert self.proc.exitcode == 0


def _try_from_child(out, q):
    try:
        with ResultsLock(out, wait=False):
            q.put("acquired")
    except ResultsLockedError as e:
        q.put(f"locked: {e}")


def try_from_another_process(out) -> str:
    q = CTX.Queue()
    p = CTX.Process(target=_try_from_child, args=(out, q))
    p.start()
    got = q.get(timeout=30)
    p.join(30)
    return got


def test_no_wait_names_the_holder_then_succeeds_once_free(tmp_path):
    h = Holder(tmp_path)
    try:
        holder = read_holder(tmp_path)
        assert holder["pid"] == h.proc.pid and holder["command"] == shlex.join(sys.argv)
        with pytest.raises(ResultsLockedError) as e:
            ResultsLock(tmp_path, wait=False).acquire()
        msg = str(e.value)
        assert str(tmp_path) in msg and f"pid {h.proc.pid}, started " in msg and "another viobench run" in msg
        assert e.value.holder["pid"] == h.proc.pid and e.value.path == tmp_path / LOCK_NAME
    finally:
        h.stop()
    assert read_holder(tmp_path) is None  # emptied on release: no stale holder
    with ResultsLock(tmp_path, wait=False) as lk:
        assert lk.held and read_holder(tmp_path)["pid"] == os.getpid()
    assert not lk.held and (tmp_path / LOCK_NAME).is_file()  # kept (never deleted), but free


def test_wait_says_who_once_and_blocks_until_released(tmp_path):
    h = Holder(tmp_path)
    said = []

    def on_wait(message):
        said.append(message)
        assert not h.released.value  # we are told before we block, while the holder still holds it
        h.release.set()  # now let the holder go: acquire() must not return before it has unlocked

    try:
        with ResultsLock(tmp_path, on_wait=on_wait) as lk:
            assert h.released.value == 1 and lk.held
            assert read_holder(tmp_path)["pid"] == os.getpid()
            assert try_from_another_process(tmp_path).startswith("locked: ")  # really ours now
    finally:
        h.stop()
    assert len(said) == 1
    assert said[0].startswith(f"waiting for another viobench run into {tmp_path} (pid {h.proc.pid}, started ")
    assert said[0].endswith(") ...")


def test_wait_with_timeout_gives_up_naming_the_holder(tmp_path, capsys):
    h = Holder(tmp_path)
    try:
        with pytest.raises(ResultsLockedError, match=rf"still holds this results folder after 0.2 s \(pid {h.proc.pid}"):
            ResultsLock(tmp_path, timeout=0.2).acquire()
        err = capsys.readouterr().err  # the default on_wait: one line on stderr
        assert err.count("waiting for another viobench run") == 1 and f"pid {h.proc.pid}" in err
        assert not h.released.value  # the holder was never disturbed
    finally:
        h.stop()


def _take_and_die(out, ready):
    ResultsLock(out, wait=False).acquire()
    ready.set()
    os.kill(os.getpid(), 9)


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    ready = CTX.Event()
    p = CTX.Process(target=_take_and_die, args=(tmp_path, ready))
    p.start()
    p.join(30)
    assert ready.is_set() and p.exitcode == -9
    assert read_holder(tmp_path)["pid"] == p.pid  # it never released: its note is still there
    with ResultsLock(tmp_path, wait=False) as lk:  # but the kernel dropped the lock with the process
        assert lk.held


def test_nested_in_one_process_and_held_until_the_outermost_exits(tmp_path):
    with ResultsLock(tmp_path, wait=False):
        with ResultsLock(tmp_path, wait=False):
            assert try_from_another_process(tmp_path).startswith("locked: ")
        assert try_from_another_process(tmp_path).startswith("locked: ")  # the inner exit kept it
    assert try_from_another_process(tmp_path) == "acquired"
    lk = ResultsLock(tmp_path).acquire()
    with pytest.raises(RuntimeError, match="already held"):
        lk.acquire()
    lk.release()
    lk.release()  # a second release is a no-op
    assert try_from_another_process(tmp_path) == "acquired"


def test_without_fcntl_it_is_a_no_op_that_warns(tmp_path, monkeypatch):
    monkeypatch.setattr(L, "fcntl", None)
    monkeypatch.setattr(L, "_warned_no_fcntl", False)
    with pytest.warns(UserWarning, match="not locked"):
        with ResultsLock(tmp_path / "out") as lk:
            assert not lk.held
    assert not (tmp_path / "out" / LOCK_NAME).exists()
