"""The run archive: one MCAP file per command run, written as it goes.

Modules: :mod:`.format` (topics, schemas, names, encoding), :mod:`.writer`,
:mod:`.reader` (reading, the archive index, recovery), :mod:`.export` (CSV, candump).

API
---
Writing::

    from tuner.archive import RunWriter
    from tuner.cli.options import archive_option

    @archive_option                      # adds --archive DIR (env SERVOTUNE_ARCHIVE,
    def identify(..., archive: Path):    # default ./servotune-runs) as ``archive``
        with RunWriter.create(archive, "identify", node, sys.argv) as run:
            network.listeners.append(run.frame_listener())   # rx frames, notifier thread
            with run.tap_sent_frames(network.bus):           # tx frames (after connect())
                ...
            run.add_frame(msg, "tx")                         # or record one frame yourself
            run.write_identity({"vendor_id": 0x1234, ...})
            run.write_parameters("before", {"speed_kp": 0.8, ...})  # tags: before/after/backup
            run.write_parameters("backup", backup, durable=True)     # on disk when it returns
            run.sync()                           # flush + os.fsync of all so far, now
            with run.open_capture("identify", ["t_s", "torque_offset_nm", ...],
                                  sample_period_s=1e-3, meta={...}) as cap:
                cap.append({"t_s": t_block, ...})            # as the samples arrive
                                                             # (one thread per capture)
            with run.capture_sink("identify", 1e-3, meta={...}) as sink:  # from a callback:
                ex.run(..., on_block=sink)       # each finished block of the experiment is
                                                 # written as it completes (signals and
                                                 # dtypes from the first block)
            run.write_capture("step", {"t_s": t, "speed_rad_s": w}, 1e-3, meta={...})
            run.write_result("identify", {...})              # see tuner/report.py for keys
        # leaving the block writes /run/end: status "ok" (exit 0); on an exception
        # "failed" (KeyboardInterrupt: "interrupted", exit 130) and the file stays valid.
        # run.close(status, exit_code) ends it explicitly (e.g. "failed", 1 for verify).
        run.path, run.name                                   # the file and its stem

Write errors (disk full, I/O error): the first OSError stops all writing and is
kept as :class:`ArchiveWriteError` (an ``ArchiveError``: exit 2, one line naming
the file and the OS error, ``run.error``). Frames (``add_frame``, the listener on
python-can's notifier thread) and the flush timer never raise, so the host keeps
receiving; every later ``write_*``/``append``/``flush``/``sync`` and ``close()``
raise it. Under an exception already leaving the ``with`` block, that exception
wins (the archive error is added as a note). ``runs export`` to a path that cannot
be written (not a directory, disk full) is one ``error:`` line, exit 2, and leaves
no partial file.

Reading (:mod:`tuner.archive.reader`, re-exported here)::

    read_run(path, *, frames=False) -> Run       # ArchiveError if truncated/damaged (the
                                                 # message names `servotune runs recover`)
    Run.meta, .identity, .parameters[tag], .captures[name].signals[sig] (np.ndarray),
        .captures[name].sample_period_s, .captures[name].meta, .results[kind], .end,
        .status ("ok"|"failed"|"interrupted"|"recovered"|"unfinished"), .frames
        (list[can.Message], only with frames=True), .command, .node, .name, .path
    iter_frames(path) -> Iterator[can.Message]
    recover_run(path, out=None) -> Path          # <stem>-recovered.mcap, never overwrites;
        # reads record by record: skips damaged chunks (CRC, compression, length) and
        # keeps what follows; /run/end says how many ("damaged_chunks")
    list_runs(archive_dir) -> list[RunSummary]   # oldest first
    RunSummary: path, run, command, node, started, started_ns, result (the status;
        also "truncated" for a killed run, "damaged" where a chunk it reads fails),
        results (tuple of result kinds), summary (one line), as_json()
    newest_run(archive_dir, *, command=None, node=None, status="ok", has_result=None)
        -> RunSummary | None       # e.g. has_result="identify" also finds tune runs
    resolve_run(archive_dir, run) -> Path        # a path, a name, a unique prefix, "latest"

File format (topics, JSON with a JSON schema, so Foxglove opens them; sample blocks binary)
-------------------------------------------------------------------------------------------
``/run/meta``         {run, command, node, argv, command_line, tool_version, started,
                      started_ns, host, python, extra}
``/drive/identity``   {identity: {...}}
``/drive/parameters`` {tag, parameters: {...}}
``/can/frames``       {count, frames: [{timestamp, arbitration_id, is_extended_id, dlc,
                      data (hex), direction rx|tx, is_error_frame, is_remote_frame, is_fd,
                      bitrate_switch, error_state_indicator, channel}]}, a batch per
                      100 frames or 100 ms
``/capture/<name>``   binary sample blocks (``servotune.columns.v1``, little-endian: a
                      28-byte header {magic STB1, block, first_index, count,
                      sample_period_s}, then one column of ``count`` values per signal;
                      layout in :mod:`.format`), blocks of 500 samples; the channel
                      metadata holds ``signals``, ``dtypes`` (every signal's),
                      ``sample_period_s`` and ``meta`` (JSON text). Files written
                      before hold JSON blocks {block, first_index, count,
                      sample_period_s, <signal>: [...] ...}; both read alike
``/capture/<name>/preview``  {index, <signal>: number ...}: one sample per message,
                      decimated to 50 Hz, log time = sample time, for Foxglove's plot
                      panel (arrays plot poorly there); ``preview_hz=None`` turns it off
``/result/<kind>``    the result object as given
``/run/end``          {status, exit_code, finished, error}; a recovered copy adds
                      ``original_end`` and ``damaged_chunks``

Files are named ``YYYYmmddTHHMMSSZ-<command>-node<N>[-k].mcap`` (UTC), created
exclusively (never overwritten), zstd-compressed, and flushed to the OS at
least every ``flush_interval_s`` (0.5 s) by a timer thread, so a run killed at
any point loses at most the last half second (and a streamed capture's unfinished
block: 500 samples for ``open_capture``, the experiment's block of 250 cycles for
``capture_sink``) and anything after a chunk damaged on disk is still read:
``servotune runs recover`` makes a valid file of the rest. What must survive even
that half second (the parameter backup before ``apply`` writes the drive) is
written with ``durable=True``. In JSON (results, the preview) NaN and infinities
are stored as ``null``; the binary sample blocks keep them.
"""

from typing import TYPE_CHECKING, Any

from tuner.errors import ArchiveError

if TYPE_CHECKING:
    from tuner.archive.reader import (
        Run,
        RunCapture,
        RunSummary,
        iter_frames,
        list_runs,
        newest_run,
        read_run,
        recover_run,
        resolve_run,
    )
    from tuner.archive.writer import ArchiveWriteError, CaptureSink, CaptureStream, RunWriter

#: Where each name lives. Loaded on first use (PEP 562): the reader and writer pull in
#: numpy, mcap and python-can, which a TAB completion of a run name must not wait for.
_LAZY = {
    **dict.fromkeys(
        (
            "Run",
            "RunCapture",
            "RunSummary",
            "iter_frames",
            "list_runs",
            "newest_run",
            "read_run",
            "recover_run",
            "resolve_run",
        ),
        "tuner.archive.reader",
    ),
    **dict.fromkeys(
        ("ArchiveWriteError", "CaptureSink", "CaptureStream", "RunWriter"), "tuner.archive.writer"
    ),
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


__all__ = [
    "ArchiveError",
    "ArchiveWriteError",
    "CaptureSink",
    "CaptureStream",
    "Run",
    "RunCapture",
    "RunSummary",
    "RunWriter",
    "iter_frames",
    "list_runs",
    "newest_run",
    "read_run",
    "recover_run",
    "resolve_run",
]
