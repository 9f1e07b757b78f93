"""RobotLink without a bridge process: what its state thread does with a message it cannot read."""

from __future__ import annotations

import threading

import workbench.app.robot as robot_module
from workbench.app.robot import RobotLink


class Stream:
    """A state subscriber that hands out ``items`` (exceptions are raised) and then nothing."""

    def __init__(self, items):
        self.items = list(items)

    def __call__(self, endpoint):
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def recv(self, timeout_s: float = 1.0):
        if self.items:
            item = self.items.pop(0)
            if isinstance(item, BaseException):
                raise item
            return item
        return None


def run_subscriber(link: RobotLink, monkeypatch, items) -> threading.Thread:
    monkeypatch.setattr(robot_module, "StateSubscriber", Stream(items))
    thread = threading.Thread(target=link._subscribe, args=(link._generation, "inproc://state"), daemon=True)
    thread.start()
    return thread


def test_an_unreadable_state_message_is_skipped_counted_and_said_once(monkeypatch):
    link = RobotLink()
    thread = run_subscriber(link, monkeypatch, [ValueError("Expecting value"), KeyError("seq"), ValueError("x")])
    while link.unreadable_states < 3 and thread.is_alive():
        thread.join(0.05)
    link._generation += 1  # what a restart or close does: the thread ends
    thread.join(2.0)
    assert not thread.is_alive() and link.unreadable_states == 3
    assert link.notice_count == 1 and "cannot read" in link.notice and "ValueError" in link.notice


def test_anything_else_ends_the_state_thread_instead_of_being_swallowed(monkeypatch):
    link = RobotLink()
    errors = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_type))
    thread = run_subscriber(link, monkeypatch, [RuntimeError("a bug in the page")])
    thread.join(2.0)
    assert not thread.is_alive() and errors == [RuntimeError]
    assert link.state is None and link.unreadable_states == 0
