"""Checkpoints a run continues from: networks, optimizers, supports, counters (frames,
updates, the target updater's schedule), RNG states and the replay buffer, written atomically
(the collector starts new episodes on resume: an episode in progress is dropped); SIGTERM and
submitit's preemption signal (what SLURM sends before a time limit) become a checkpoint, then
a clean exit or submitit's requeue."""

from __future__ import annotations

import faulthandler
import os
import random
import shutil
import signal
import sys
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torchrl.data import ReplayBuffer


class Checkpointer:
    """Atomic checkpoints of everything a run needs to continue.

    A checkpoint is a directory ``checkpoints/frames_<N>`` holding ``state.pt`` (networks,
    optimizers, supports, counters, RNG states) and, when ``save_buffer``, the replay buffer
    (TorchRL's ``dumps``). It is written under a temporary name and renamed when complete;
    ``checkpoints/latest`` (a one-line file, replaced atomically) names the newest complete
    one. A run killed at any moment, even while writing, resumes from the last complete
    checkpoint.
    """

    def __init__(self, run_dir: Path, keep: int = 2) -> None:
        self.dir = run_dir / "checkpoints"
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"checkpoint.keep={keep} must be an integer >= 1")
        self.keep = keep

    def latest(self) -> Path | None:
        """The newest complete checkpoint, or ``None`` when there is none."""
        pointer = self.dir / "latest"
        if not pointer.is_file():
            return None
        path = self.dir / pointer.read_text().strip()
        return path if (path / "state.pt").is_file() else None

    def save(self, frames: int, state: dict, buffer: ReplayBuffer | None = None) -> Path:
        """Write ``state`` (and ``buffer``) as the checkpoint of ``frames``; keep the newest
        ``keep`` checkpoints."""
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"frames_{frames:012d}"
        final, tmp = self.dir / name, self.dir / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save(state, tmp / "state.pt")
        if buffer is not None:
            buffer.dumps(tmp / "buffer")
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        pointer_tmp = self.dir / ".latest.tmp"
        pointer_tmp.write_text(name + "\n")
        os.replace(pointer_tmp, self.dir / "latest")
        for old in sorted(p for p in self.dir.glob("frames_*") if p.is_dir())[: -self.keep]:
            shutil.rmtree(old, onerror=_warn_undeleted)
        return final

    def load(self, path: Path, buffer: ReplayBuffer | None = None) -> dict:
        """The state saved in ``path``; fills ``buffer`` when the checkpoint holds one."""
        state = torch.load(path / "state.pt", weights_only=False)
        if buffer is not None:
            self.load_buffer(path, buffer)
        return state

    def load_buffer(self, path: Path, buffer: ReplayBuffer) -> None:
        """Fill ``buffer`` from the checkpoint ``path`` when it holds one."""
        if (path / "buffer").exists():
            buffer.loads(path / "buffer")


def _warn_undeleted(function, path, excinfo) -> None:
    """``shutil.rmtree``'s error handler for old checkpoints: a failure is reported (it was
    ignored, and a disk filling up with checkpoints said nothing), and the run goes on."""
    warnings.warn(f"could not delete old checkpoint file {path}: {excinfo[1]}", RuntimeWarning, 2)


def rng_state() -> dict:
    """The states of torch's (CPU and, once used, CUDA), NumPy's and Python's generators."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _restore_wakeup(fd: int) -> None:
    """``signal.set_wakeup_fd(fd)``; none at all if ``fd`` was closed meanwhile (a signal's
    byte must not go to whatever file reuses the number)."""
    try:
        signal.set_wakeup_fd(fd)
    except (ValueError, OSError):
        try:
            signal.set_wakeup_fd(-1)
        except (ValueError, OSError):  # not the main thread: nothing of ours to undo there
            pass


#: the GracefulExit objects whose watcher holds the wakeup descriptor (see _after_fork_in_child)
_WATCHING: weakref.WeakSet = weakref.WeakSet()


def _after_fork_in_child() -> None:
    for flag in list(_WATCHING):
        flag._forget_watcher_after_fork()
    _WATCHING.clear()


os.register_at_fork(after_in_child=_after_fork_in_child)


class GracefulExit:
    """Turns SIGTERM (what ``kill`` and SLURM send) and submitit's preemption signal (SIGUSR2
    unless ``SUBMITIT_PREEMPT_SIGNAL`` names another; SLURM sends it shortly before the time
    limit, and submitit's handler requeues the job and exits at once) into a flag the loop
    checks, so that the run writes a checkpoint first. :meth:`finish`, called after it, puts
    the previous handlers back and hands the caught signal to the one that was there before
    (submitit's: the job is requeued and resumes from that checkpoint); in place of the default
    handler it ends the process with status 0. SIGKILL cannot be caught: the run then resumes
    from the previous checkpoint."""

    #: seconds a run may take to finish after a caught signal before :meth:`_stuck` acts
    #: (under SLURM's default KillWait of 30 s, after which SIGKILL follows)
    grace_s = 15.0

    def __init__(self) -> None:
        self.requested = False
        self.signum: int | None = None
        #: set by the loop while it waits for the collector's next batch, when its state is
        #: that of the last whole batch
        self.waiting = False
        #: called by :meth:`_stuck` to write the checkpoint (the loop sets it)
        self.checkpoint: Callable[[], None] | None = None
        self._previous: dict[int, object] = {}
        #: the status :meth:`_watch_exit` ends a blocked exit with
        self.exit_code = 0
        # taken, never given back, by whoever starts the watchdog first (a non-blocking
        # acquire: a signal handler that waited for it could wait on its own thread)
        self._watchdog_started = threading.Lock()
        self._watchdog_armed = threading.Event()  # set once the token's taker has armed it
        self._dump_armed = False
        self._wakeup: tuple[int, int] | None = None  # the pipe the watcher reads (_watch_signals)
        self._previous_wakeup = -1
        for sig in self.signals():
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: Python delivers signals to that one only
                warnings.warn(
                    "train() runs outside the main thread: SIGTERM and the preemption signal "
                    "will not write a checkpoint (they end the process as usual)",
                    RuntimeWarning,
                    stacklevel=2,
                )
                break
        if self._previous:
            self._start_watcher()

    def _start_watcher(self) -> None:
        """Watch the signals from a thread of their own, so that a signal is caught even while
        the main thread is blocked in C for good.

        The kernel hands a signal sent to the process (``kill``, SLURM's ``scancel``) to any of
        its threads that does not block it; Python's C handler then notes it where it ran, but
        runs the Python handler only in the main thread, at its next bytecode. A main thread
        blocked in a read that nothing will answer (the collector's workers, killed by the same
        signal, never acknowledge the weights it sent them) runs none: the process-group test
        hung for 300 s that way, its main thread in ``_wait_for_ack``'s pipe read, no handler
        run and so no watchdog started. The C handler also writes the signal's number to
        :func:`signal.set_wakeup_fd`'s descriptor, whichever thread it ran in: a thread blocked
        reading it calls :meth:`_handle` itself (and passes every byte on to a descriptor set
        before, if any)."""
        read, write = os.pipe()
        os.set_blocking(write, False)  # as set_wakeup_fd requires
        try:
            self._previous_wakeup = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
        except (ValueError, OSError):  # not the main thread, or no such support here
            os.close(read)
            os.close(write)
            return
        self._wakeup = (read, write)
        _WATCHING.add(self)
        # the watcher passes every byte on to the descriptor set before, through a copy of its
        # own: should its owner close it meanwhile, the number may be reused by another file
        forward = -1
        if self._previous_wakeup >= 0:
            try:
                forward = os.dup(self._previous_wakeup)
            except OSError:
                pass
        threading.Thread(target=self._watch_signals, args=(read, forward), daemon=True).start()

    def _watch_signals(self, read: int, forward: int) -> None:
        ours = {int(sig) for sig in self._previous}
        try:
            stopped = False
            while not stopped:
                data = os.read(read, 64)
                stopped = not data or 0 in data  # closed, or finish()'s zero byte
                data = data.replace(b"\0", b"")
                if forward >= 0 and data:
                    try:
                        os.write(forward, data)
                    except OSError:  # full or closed: its owner's loss, as for Python's writes
                        pass
                for signum in data:
                    if signum in ours:
                        self._caught_elsewhere(signum)
        except OSError:
            pass
        finally:
            os.close(read)
            if forward >= 0:
                os.close(forward)

    def _caught_elsewhere(self, signum: int) -> None:
        """The watcher's share of :meth:`_handle`: only where nothing has started the watchdog
        yet (the main thread's handler has not run), so that the bytes of a signal the main
        thread handled change nothing (not ``signum`` of a later signal, not ``requested`` that
        the loop's error path reset)."""
        if not self._watchdog_started.acquire(blocking=False):
            return
        self.requested = True
        if self.signum is None:  # the main thread's handler, if it ran meanwhile, has the say
            self.signum = signum
        self._arm_watchdog()

    def _stop_watcher(self) -> None:
        """Give the wakeup descriptor back and end the watcher (a zero byte: no signal's)."""
        _WATCHING.discard(self)
        if self._wakeup is None:
            return
        read, write = self._wakeup
        self._wakeup = None
        _restore_wakeup(self._previous_wakeup)
        try:
            os.write(write, b"\0")
        except OSError:
            pass
        os.close(write)

    def _forget_watcher_after_fork(self) -> None:
        """In a forked child, which is not the run: the pipe is the parent's, and the child's
        signals written into it would reach the parent's watcher (a worker terminated at
        shutdown made the parent stop as if signalled). The child gets the previous descriptor
        and the previous handlers back (so that ``terminate()`` ends a forked worker again),
        and closes its copies of the pipe."""
        if self._wakeup is None:
            return
        for sig, handler in self._previous.items():
            try:
                signal.signal(sig, handler)
            except (TypeError, ValueError, OSError):  # a handler Python cannot set back
                pass
        _restore_wakeup(self._previous_wakeup)
        for fd in self._wakeup:
            try:
                os.close(fd)
            except OSError:
                pass
        self._wakeup = None

    @staticmethod
    def signals() -> list[int]:
        """SIGTERM and submitit's preemption signal."""
        name = os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2").upper()
        preempt = getattr(signal, name if name.startswith("SIG") else f"SIG{name}", None)
        return [signal.SIGTERM, *([preempt] if preempt not in (None, signal.SIGTERM) else [])]

    @property
    def name(self) -> str:
        """The caught signal's name (``"SIGTERM"``, ``"SIGUSR2"``), or ``""``."""
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _handle(self, signum, frame) -> None:
        """Python's handler, in the main thread: the last signal caught is the one handed on
        (set before the watchdog starts: a signal handled inside this one has the last say)."""
        self.requested = True
        self.signum = signum
        if self._watchdog_started.acquire(blocking=False):
            self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        """Start :meth:`_stuck`'s timer and the traceback dump; called once, by the taker of
        the token."""
        timer = threading.Timer(self.grace_s, self._stuck)
        timer.daemon = True
        timer.start()
        # should even the watchdog not get to run (a thread holding the interpreter in C
        # code), every thread's traceback goes to stderr after four grace periods: from C,
        # without the interpreter, so that a hang says where it is
        try:
            faulthandler.dump_traceback_later(4 * self.grace_s, exit=False, file=sys.__stderr__)
            self._dump_armed = True
        except (AttributeError, OSError, ValueError):  # no stderr with a file descriptor
            pass
        finally:
            self._watchdog_armed.set()

    def _stuck(self) -> None:
        """The run has not finished ``grace_s`` after the signal. A worker killed by the same
        signal halfway through writing a batch can leave the loop blocked on the rest of it for
        good; blocked there, the loop's state is that of the last whole batch, so it is
        checkpointed from here, the signal handed on (submitit's requeue) and the process
        ended; so is a run blocked shutting its killed workers down once its checkpoint is
        written (looked for every second until :meth:`finish`). Blocked anywhere else, it is
        left to finish (or to SLURM's SIGKILL)."""
        if not self.waiting or self.checkpoint is None:
            if self._previous:  # not finished: look again (the loop may block later, closing)
                timer = threading.Timer(1.0, self._stuck)
                timer.daemon = True
                timer.start()
            return
        print(
            f"{self.name}: the collector did not return {self.grace_s:.0f} s after the signal; "
            "checkpointing the last whole batch from the watchdog",
            flush=True,
        )
        code = 0
        try:
            self.checkpoint()
            previous = self._previous.get(self.signum)
            if callable(previous):
                previous(self.signum, None)
        except SystemExit as done:  # submitit's handler requeues, then exits
            code = done.code if isinstance(done.code, int) else 0
        except BaseException as error:  # noqa: BLE001 - report, then end the process anyway
            print(f"{self.name}: watchdog checkpoint failed: {error!r}", flush=True)
            code = 1
        finally:
            sys.stdout.flush()
            os._exit(code)

    def _watch_exit(self) -> None:
        """Started by :meth:`finish` after a caught signal, the checkpoint written. Once the
        main thread stops (the interpreter's shutdown: joining threads, atexit hooks such as
        multiprocessing's joining a dead worker's queue), the process gets ``grace_s`` to end
        and is then ended with the status it was exiting with. If the main thread goes on
        instead (its ``SystemExit`` caught: a test, a launcher running its next job in this
        process), nothing is done."""
        main = threading.main_thread()
        deadline = time.monotonic() + self.grace_s
        while main.is_alive():
            if time.monotonic() > deadline:
                return
            time.sleep(0.1)
        time.sleep(self.grace_s)
        print(
            f"{self.name}: the process had not exited {self.grace_s:.0f} s after its checkpoint "
            "was written; ending it",
            flush=True,
        )
        sys.stderr.flush()
        os._exit(self.exit_code)

    def finish(self) -> None:
        """Put the previous handlers back; then, if a signal was caught, call the handler that
        was installed for it before (e.g. submitit's requeue, which exits). Where that was the
        default handler (which would have ended the process), end it now with status 0, the
        checkpoint written: a sweep on Hydra's basic launcher stops there instead of starting
        its next job (one signal per job had to stop it)."""
        # from here no watchdog starts: the watcher's late bytes of a handled signal included;
        # one that was started is waited for (briefly), so that its dump is cancelled below
        if not self._watchdog_started.acquire(blocking=False):
            self._watchdog_armed.wait(1.0)
        previous = self._previous.get(self.signum)
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}
        self._stop_watcher()
        if self._dump_armed:  # the loop got here: no hang to report
            faulthandler.cancel_dump_traceback_later()
            self._dump_armed = False
        if not self.requested:
            return
        # the checkpoint is written: what is left is the process's exit, which a dead worker
        # can block for good past the loop's watchdog (see _watch_exit)
        watch = threading.Thread(target=self._watch_exit, daemon=True)
        if callable(previous):
            try:
                previous(self.signum, None)
            except SystemExit as done:  # submitit's requeue: the status it exits with
                self.exit_code = (
                    done.code if isinstance(done.code, int) else int(done.code is not None)
                )
                watch.start()
                raise
        elif previous == signal.SIG_DFL:
            print(f"{self.name}: stopping the process (and any sweep it runs)", flush=True)
            watch.start()
            raise SystemExit(0)
