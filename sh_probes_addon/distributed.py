"""Bake on a Dask distributed cluster: one task per part, each a fresh bake process, then the merge.

``bake ... --dask SCHEDULER_ADDRESS`` ends up in ``run_from_args``. The client (this process, no bpy)
submits one task per part; a worker runs ``bake_part``, which spawns a new interpreter for
``bake SCENE.blend ... --part I/N --out PART`` (never a fork: bpy must own its process) and waits.
Dask retries a task whose process failed, and re-runs it elsewhere when its worker dies. Part files
are written atomically, so a re-run simply replaces them, with the same bits. The client then merges.

dask.distributed is an optional extra (requirements-distributed.txt), imported only here and only
when a distributed bake runs; the add-on inside Blender never needs it. See docs/farm.md.
"""

import argparse
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
import uuid

from . import partition
from .errors import BakeError
from .volume import ProbeVolume, write_atomic

__all__ = ["add_arguments", "run_from_args", "forwarded_bake_args", "bake_distributed", "bake_part"]

DEFAULT_RETRIES = 2
WORKER_WAIT_SECONDS = 60.0
SCHEDULER_TIMEOUT_SECONDS = 30.0
# Lines of a failed part's output quoted in the error.
_OUTPUT_TAIL_LINES = 5

# Bake options the client keeps for itself: the part bakes get their own --out and --part, the
# client writes the report, and no part may modify the .blend.
_CLIENT_ONLY = {"out", "part", "report", "save", "dask", "dask_part_count", "dask_retries", "dask_parts",
                "dask_bake_command", "bake_parser", "run_command"}


def _import_distributed():
    try:  # an optional dependency (requirements-distributed.txt), so imported only when --dask asks for it
        import distributed
    except ImportError:
        raise BakeError("--dask needs dask.distributed: pip install -r requirements-distributed.txt") from None
    return distributed


def add_arguments(parser):
    """Add the --dask options to the bake command's parser; call it after every other bake option."""
    group = parser.add_argument_group("distributed bake (needs requirements-distributed.txt, see docs/farm.md)")
    group.add_argument("--dask", metavar="SCHEDULER_ADDRESS",
                       help="bake the parts as tasks on this Dask scheduler (e.g. tcp://10.0.0.5:8786), then merge")
    group.add_argument("--dask-part-count", type=int, default=0, metavar="N",
                       help="number of parts (default: one per worker thread of the cluster)")
    group.add_argument("--dask-chunks", dest="dask_part_count", type=int, help=argparse.SUPPRESS)  # old name
    group.add_argument("--dask-retries", type=int, default=DEFAULT_RETRIES, metavar="N",
                       help=f"times Dask re-runs a failed part (default {DEFAULT_RETRIES})")
    group.add_argument("--dask-parts", metavar="DIR",
                       help="directory for the part files, at the same path on every worker "
                            "(default: VOL.exr.parts beside --out, removed after the merge)")
    group.add_argument("--dask-bake-command", metavar="CMD",
                       help="how a worker starts a bake, e.g. 'blender -b -c sh_probes' "
                            "(default: the worker's own python -m sh_probes_addon)")
    group.add_argument("--dask-chunk-command", dest="dask_bake_command", help=argparse.SUPPRESS)  # old name
    parser.set_defaults(bake_parser=parser)


def run_from_args(args, progress=None):
    """The bake command's --dask branch: ``if args.dask: return distributed.run_from_args(args)``."""
    parser = args.bake_parser
    if getattr(args, "part", None) != parser.get_default("part"):
        raise BakeError("--part and --dask do not combine: --dask splits the bake itself (see --dask-part-count)")
    if args.dask_part_count < 0 or args.dask_retries < 0:
        raise BakeError("--dask-part-count and --dask-retries must be >= 0")
    blend_path, bake_args = forwarded_bake_args(parser, args)
    report = bake_distributed(
        blend_path, args.out, bake_args, args.dask, args.dask_part_count or None,
        progress=progress or _print_progress, retries=args.dask_retries, parts_dir=args.dask_parts,
        bake_command=shlex.split(args.dask_bake_command) if args.dask_bake_command else None,
    )
    if getattr(args, "report", None):
        write_atomic(args.report, json.dumps(report, indent=2).encode())
    print(f"sh_probes: baked {report['part_count']} parts on {len(report['workers'])} workers in "
          f"{report['timings']['total']:.1f} s (merge {report['timings']['merge']:.2f} s) into {args.out}")
    return 0


def _print_progress(fraction, message):
    print(f"sh_probes: [{fraction:4.0%}] {message}", flush=True)


def forwarded_bake_args(parser, args):
    """(blend path, argv) for the part bakes: every bake option the user gave, minus the client's own.

    Rebuilt from the parsed namespace (argparse keeps no raw argv, and abbreviations make raw argv
    unsafe to filter), then parsed again to prove the parts see exactly the same values.
    """
    actions = parser._actions  # argparse has no public list of a parser's actions
    positionals = [action for action in actions if not action.option_strings]
    if len(positionals) != 1:
        raise BakeError(f"the bake command must take exactly one positional argument, has {len(positionals)}")
    blend_path = getattr(args, positionals[0].dest)
    argv, forwarded = [], []
    for action in actions:
        client_only = action.dest in _CLIENT_ONLY or argparse.SUPPRESS in (action.dest, action.default)
        if not action.option_strings or client_only:
            continue
        value = getattr(args, action.dest, action.default)
        if value == action.default:
            continue
        option = max(action.option_strings, key=len)
        forwarded.append((action.dest, option))
        if isinstance(action, argparse.BooleanOptionalAction):
            argv.append(action.option_strings[0] if value else f"--no-{action.option_strings[0][2:]}")
        elif action.nargs == 0 and action.const is not None:  # store_true / store_false / store_const
            argv.append(option)
        elif action.nargs == 0:  # count
            argv.extend([option] * int(value))
        elif isinstance(value, (list, tuple)) and action.nargs in (None, "?"):  # append
            argv.extend(f"{option}={item}" for item in value)
        elif isinstance(value, (list, tuple)):
            argv.extend([option, *(str(item) for item in value)])
        else:
            argv.append(f"{option}={value}")
    try:
        reparsed = parser.parse_args([os.fspath(blend_path), *argv, f"--out={args.out}"])
    except SystemExit:
        raise BakeError(f"cannot pass these options on to the part bakes: {shlex.join(argv)}") from None
    for dest, option in forwarded:
        if getattr(reparsed, dest) != getattr(args, dest):
            raise BakeError(f"cannot pass {option} on to the part bakes: it reads back as {getattr(reparsed, dest)!r}")
    return os.fspath(blend_path), argv


def bake_distributed(blend_path, out_path, bake_args, scheduler_address, part_count=None, progress=None,
                     retries=DEFAULT_RETRIES, parts_dir=None, bake_command=None,
                     worker_timeout=WORKER_WAIT_SECONDS):
    """Bake ``blend_path`` as ``part_count`` part tasks on a Dask cluster and merge them into ``out_path``.

    bake_args: bake options for every part (no --out, --part or --dask); scheduler_address: e.g.
    'tcp://10.0.0.5:8786'; part_count: None for one part per worker thread; progress(fraction,
    message) after each part; retries: Dask re-runs of a failed part; parts_dir: where the parts go,
    at the same path on every worker (None: ``out_path + '.parts'``, removed after the merge);
    bake_command: argv prefix a worker runs the bake with (None: its python -m sh_probes_addon).
    Every path must mean the same file on the client and on the workers (shared storage).
    Returns the report: scheduler, workers {address: threads}, part_count, parts (per part: worker,
    seconds, peak RSS in MiB and CPU seconds of the part's bake process), timings {bake, merge, total} in seconds.
    Raises BakeError when the cluster cannot be reached or a part fails after its retries.
    """
    distributed = _import_distributed()

    started = time.perf_counter()
    blend_path, out_path = os.path.abspath(blend_path), os.path.abspath(out_path)
    if not os.path.isfile(blend_path):
        raise BakeError(f"{blend_path}: no such .blend file")
    if not os.access(os.path.dirname(out_path), os.W_OK):
        raise BakeError(f"{out_path}: cannot write to its directory")
    if part_count is not None and part_count < 1:
        raise BakeError(f"part count must be >= 1, got {part_count}")
    try:
        client = distributed.Client(scheduler_address, timeout=SCHEDULER_TIMEOUT_SECONDS, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise BakeError(f"cannot reach the Dask scheduler at {scheduler_address}: {error}") from None
    with client:
        try:
            client.wait_for_workers(1, timeout=worker_timeout)
        except TimeoutError:
            raise BakeError(f"no Dask worker joined {scheduler_address} within {worker_timeout:g} s") from None
        workers = dict(client.nthreads())
        count = part_count or sum(workers.values())
        own_parts_dir = parts_dir is None
        parts_dir = os.path.abspath(out_path + ".parts" if own_parts_dir else parts_dir)
        if count == 1:
            part_paths = [out_path]  # the one part is the whole bake
        else:
            os.makedirs(parts_dir, exist_ok=True)
            part_paths = [os.path.join(parts_dir, partition.part_file_name(index, count)) for index in range(count)]
        run = uuid.uuid4().hex[:12]
        futures = {}
        for index, part_path in enumerate(part_paths):
            # --resume: a retried part continues from the render batches its killed run left on disk.
            argv = ["bake", blend_path, *bake_args, "--resume", "--out", part_path]
            if count > 1:
                argv += ["--part", f"{index}/{count}"]
            future = client.submit(bake_part, argv, bake_command, key=f"sh_probes-{run}-part-{index}-of-{count}",
                                   retries=retries, pure=False)
            futures[future] = index
        results = {}
        try:
            for future in distributed.as_completed(list(futures), loop=client.loop):
                index = futures[future]
                try:
                    results[index] = future.result()
                except Exception as error:  # the task's own BakeError, or KilledWorker after repeated deaths
                    raise BakeError(f"part {index}/{count} failed after {retries} retries: {error}") from None
                if progress is not None:
                    progress(len(results) / count, f"part {index}/{count} done on {results[index]['worker']} "
                             f"in {results[index]['seconds']:.1f} s ({len(results)} of {count} parts)")
        finally:
            client.cancel(list(futures))  # on failure or Ctrl-C; finished tasks are unaffected
    baked = time.perf_counter()
    if count > 1:
        partition.merge([ProbeVolume.load(path) for path in part_paths], names=part_paths).save(out_path)
        if own_parts_dir:
            shutil.rmtree(parts_dir)
    finished = time.perf_counter()
    return {
        "scheduler": scheduler_address,
        "workers": workers,
        "part_count": count,
        "retries": retries,
        "parts_dir": None if count == 1 or own_parts_dir else parts_dir,
        "parts": [dict(results[index], index=index) for index in range(count)],
        "timings": {"bake": baked - started, "merge": finished - baked, "total": finished - started},
    }


def bake_part(argv, bake_command=None):
    """Dask task: run ``bake_command + argv`` (one part's bake) in a fresh process on this worker.

    bake_command None runs this worker's own ``python -m sh_probes_addon``. Returns {worker, host,
    seconds, peak_rss_mib, cpu_seconds}: the peak resident size and the CPU time of this part's
    process (with the processes it waited for), None where the OS does not report them. A non-zero
    exit raises BakeError quoting the end of the process's output, so Dask retries the part.
    """
    from distributed import get_worker  # the optional dependency again, on a worker that has it

    command = list(bake_command) if bake_command else [sys.executable, "-m", "sh_probes_addon"]
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    environment = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [package_root] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    started = time.perf_counter()
    process = subprocess.Popen(command + list(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, env=environment, text=True, errors="replace")
    with process.stdout:
        output = process.stdout.read()
    returncode, peak_rss_mib, cpu_seconds = _wait_with_usage(process)
    seconds = time.perf_counter() - started
    if returncode != 0:
        tail = " | ".join(line for line in output.strip().splitlines()[-_OUTPUT_TAIL_LINES:])
        raise BakeError(f"{shlex.join(command + list(argv))} exited with status {returncode} on "
                        f"{socket.gethostname()}: {tail or 'no output'}")
    return {"worker": get_worker().address, "host": socket.gethostname(), "seconds": seconds,
            "peak_rss_mib": peak_rss_mib, "cpu_seconds": cpu_seconds}


def _wait_with_usage(process):
    """(exit status, peak RSS in MiB, user + system CPU seconds) of a Popen whose output is read, reaped
    with wait4 where the OS has it (else the usage is None, None)."""
    if not hasattr(os, "wait4"):  # Windows
        return process.wait(), None, None
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
    peak_mib = usage.ru_maxrss / (2**20 if sys.platform == "darwin" else 2**10)  # bytes on macOS, KiB elsewhere
    return process.returncode, peak_mib, usage.ru_utime + usage.ru_stime
