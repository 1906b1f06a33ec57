"""Helpers of tools/mutation.sh: sample a cosmic-ray session, run it time-boxed, report.

    python tools/mutation.py sample SESSION [--n 150] [--files a.py,b.py,...]
    python tools/mutation.py run SESSION CONFIG [--budget SECONDS]
    python tools/mutation.py report SESSION [--out DIR]
    python tools/mutation.py retry SESSION

`retry` makes the survivors of a finished session pending again, so that `run` tries only
them (and any mutants the budget left pending) against changed tests.

`sample` keeps `n` work items spread evenly over the chosen files (the same number per
file, evenly spaced through each file's mutations in source order) and marks every other
item skipped; the pick depends only on the session's items, so the same source gives the
same sample. `run` executes the pending items one by one in a fixed order (round-robin over
the files, so a run cut by the budget still samples every file), stopping before the next
mutant once the budget is spent; it restores each mutated file as cosmic-ray does. `report`
prints the counts and writes survivors.txt (each surviving mutant's diff).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

from cosmic_ray.config import load_config
from cosmic_ray.mutating import mutate_and_test
from cosmic_ray.work_db import WorkDB, WorkResultStorage, use_db
from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

DEFAULT_FILES = (
    "birffd_cl/core/solver.py",
    "birffd_cl/core/closed_form.py",
    "birffd_cl/engine/warpmap.py",
    "birffd_cl/core/grid.py",
    "birffd_cl/core/chain.py",
)


def _key(item):
    m = item.mutations[0]
    return (tuple(m.start_pos), tuple(m.end_pos), m.operator_name, m.occurrence)


def _by_file(items):
    groups = defaultdict(list)
    for item in items:
        groups[str(item.mutations[0].module_path)].append(item)
    for group in groups.values():
        group.sort(key=_key)
    return groups


def _order(items):
    """Round-robin over the files (sorted), each file's items in source order."""
    groups = _by_file(items)
    files = sorted(groups)
    out = []
    for i in range(max((len(g) for g in groups.values()), default=0)):
        out += [groups[f][i] for f in files if i < len(groups[f])]
    return out


def sample(args):
    files = args.files.split(",") if args.files else list(DEFAULT_FILES)
    with use_db(args.session, WorkDB.Mode.open) as db:
        groups = _by_file(db.pending_work_items)
        missing = [f for f in files if f not in groups]
        if missing:
            sys.exit(f"no mutants in {missing}")
        keep = set()
        per, extra = divmod(args.n, len(files))
        for i, f in enumerate(files):
            group = groups[f]
            k = min(len(group), per + (i < extra))
            # evenly spaced through the file: item floor((j + 1/2) len / k), j = 0..k-1
            keep |= {group[int((j + 0.5) * len(group) / k)].job_id for j in range(k)}
            print(f"{f}: {k} of {len(group)} mutants")
        drop = [it.job_id for g in groups.values() for it in g if it.job_id not in keep]
        db.set_multiple_results(
            drop, WorkResult(output="not in the sample", worker_outcome=WorkerOutcome.SKIPPED)
        )
        print(f"sample: {len(keep)} of {sum(map(len, groups.values()))} mutants")


def run(args):
    cfg = load_config(args.config)
    deadline = time.monotonic() + args.budget
    with use_db(args.session, WorkDB.Mode.open) as db:
        pending = _order(db.pending_work_items)
        for n, item in enumerate(pending):
            if time.monotonic() >= deadline:
                print(f"budget spent: {len(pending) - n} mutants left pending", flush=True)
                break
            t0 = time.monotonic()
            result = mutate_and_test(item.mutations, cfg.test_command, cfg.timeout)
            db.set_result(item.job_id, result)
            m = item.mutations[0]
            print(
                f"[{n + 1}/{len(pending)}] {time.monotonic() - t0:5.1f}s "
                f"{(result.test_outcome or result.worker_outcome).value}: {m.module_path}:"
                f"{m.start_pos[0]} {m.operator_name}#{m.occurrence}",
                flush=True,
            )


def report(args):
    counts = defaultdict(int)
    survivors = []
    with use_db(args.session, WorkDB.Mode.open) as db:
        pending = len(db.pending_work_items)
        for item, result in db.completed_work_items:
            if result.worker_outcome == WorkerOutcome.SKIPPED:
                counts["skipped (not sampled)"] += 1
                continue
            outcome = (result.test_outcome or result.worker_outcome).value
            counts[outcome] += 1
            if result.test_outcome == TestOutcome.SURVIVED:
                m = item.mutations[0]
                survivors.append(
                    (
                        str(m.module_path),
                        m.start_pos[0],
                        m.operator_name,
                        m.occurrence,
                        result.diff or "",
                    )
                )
    survivors.sort()
    counts["pending"] = pending
    summary = {k: counts[k] for k in sorted(counts)}
    print(json.dumps(summary, indent=1))
    if args.out:
        out = Path(args.out)
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        with open(out / "survivors.txt", "w") as fh:
            for path, line, op, occ, diff in survivors:
                fh.write(f"=== {path}:{line} {op}#{occ}\n{diff}\n")
        print(f"{len(survivors)} survivors: {out / 'survivors.txt'}")


def retry(args):
    with use_db(args.session, WorkDB.Mode.open) as db:
        ids = [
            item.job_id
            for item, result in db.completed_work_items
            if result.test_outcome == TestOutcome.SURVIVED
        ]
        with db._session_maker.begin() as session:  # cosmic-ray has no public delete
            session.query(WorkResultStorage).filter(WorkResultStorage.job_id.in_(ids)).delete(
                synchronize_session=False
            )
    print(f"{len(ids)} survivors pending again")


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("sample")
    p.add_argument("session")
    p.add_argument("--n", type=int, default=150)
    p.add_argument("--files", default="")
    p.set_defaults(func=sample)
    p = sub.add_parser("run")
    p.add_argument("session")
    p.add_argument("config")
    p.add_argument("--budget", type=float, default=1800.0)
    p.set_defaults(func=run)
    p = sub.add_parser("report")
    p.add_argument("session")
    p.add_argument("--out", default="")
    p.set_defaults(func=report)
    p = sub.add_parser("retry")
    p.add_argument("session")
    p.set_defaults(func=retry)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
