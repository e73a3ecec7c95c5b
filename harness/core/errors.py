"""Project-wide error types: each names the file, scan, viewpoint or episode it is about."""

from __future__ import annotations


class HarnessError(Exception):
    """Base class of every error the harness raises on purpose."""


class InputError(HarnessError):
    """An input file cannot be read or parsed (missing, a folder, a FIFO, not UTF-8, bad
    JSON, ...); the message starts with the file."""

    def __init__(self, file: object, message: str) -> None:
        self.file = str(file)
        self.reason = message
        super().__init__(f"{self.file}: {message}")

    def __reduce__(self) -> tuple[object, ...]:
        # Rebuilt from its message and fields (the default would call __init__ with the
        # message only), so it crosses a process boundary (replay --workers) intact.
        return (_restore, (type(self), self.args, dict(self.__dict__)))


def _restore(cls: type[Exception], args: tuple[object, ...], state: dict[str, object]
             ) -> Exception:
    e = cls.__new__(cls)
    Exception.__init__(e, *args)
    e.__dict__.update(state)
    return e


class WorldError(InputError):
    """A world file is malformed or inconsistent.

    The message always starts with the offending file, then the scan / viewpoint / episode.
    """

    def __init__(self, file: object, message: str, *, scan: str | None = None,
                 viewpoint: str | None = None, episode: str | None = None) -> None:
        self.file = str(file)
        self.scan = scan
        self.viewpoint = viewpoint
        self.episode = episode
        where = [f"scan {scan}" if scan else "", f"viewpoint {viewpoint}" if viewpoint else "",
                 f"episode {episode}" if episode else ""]
        loc = ", ".join(w for w in where if w)
        super().__init__(file, f"{loc + ': ' if loc else ''}{message}")
        self.reason = message


class CacheMiss(HarnessError):
    """A strict cache lookup found nothing: a setup problem, never an agent's failure.

    Replay stops on it (it is not recorded as one episode's error), since every later episode
    would miss the same way; the message says what is missing and how to fill it.
    """


class AgentProcessError(HarnessError):
    """An isolated agent's process died or broke the protocol (``harness.runtime.isolate``): the run
    stops, as on a cache miss, since the agent's state is gone; the message names the agent,
    the episode's handle and the process's last stderr lines."""


class IllegalMoveError(HarnessError):
    """An agent or a prediction moved between two viewpoints that are not joined by an edge."""


class PredictionError(HarnessError):
    """A predictions file (REVERIE submission format) cannot be scored; names the instr_id."""


class RunRecordError(HarnessError):
    """A run folder read by ``score`` / ``tables`` / ``show`` is malformed; names the file."""


class OptionError(HarnessError):
    """A command-line option or agent argument is out of range or unknown; names it."""
