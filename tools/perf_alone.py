#!/usr/bin/env python3
"""Where a process runs while the machine's other core idles, from a system-wide profile.

Record on a 2-core machine (every CPU's samples, the idle task's included), then read:

    perf record -a -e cpu-clock -F 499 --call-graph dwarf,12288 -D 9000 -o P.data -- \
        BENCH --bench --profile-time 25 train_step_mid/batch4_packed
    perf script -i P.data -F comm,tid,cpu,time,event,ip,sym > P.txt
    python3 tools/perf_alone.py P.txt --comm train_step [--top 30] [--skip-last 0.6]

A sample of the process is "alone" when the other CPU's nearest sample (within 3 ms) is the
idle task (`swapper`). Prints the share of the process's samples that ran alone, per thread,
and the alone samples grouped by their leaf function and the first frames of the model's and
Burn's code on the stack. `--skip-last` leaves out the last seconds (the process's exit).
"""
import argparse
import bisect
import collections
import re

HEADER = re.compile(r"\s*(\S+)\s+(\d+)\s+\[(\d+)\]\s+([\d.]+):\s+(\S+):")
FRAMES = ("maxv1", "burn_flex::ops", "burn_autodiff::ops", "gemm_basic", "burn_optim")


def samples(path):
    """(cpu, time, comm, tid, stack) per cpu-clock sample."""
    out, head, stack = [], None, []
    with open(path) as f:
        for line in f:
            if line.startswith(("\t", " ")):
                if line.strip():
                    parts = line.strip().split(None, 1)
                    stack.append(parts[-1])
                continue
            if head:
                out.append((*head, stack))
            head, stack = None, []
            m = HEADER.match(line)
            if m and m.group(5) == "cpu-clock":
                head = (int(m.group(3)), float(m.group(4)), m.group(1), int(m.group(2)))
    if head:
        out.append((*head, stack))
    return out


def short(frame, width=50):
    for _ in range(3):
        frame = re.sub(r"<[^<>]*>", "", frame)
    return frame[:width]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("script", help="output of `perf script -F comm,tid,cpu,time,event,ip,sym`")
    ap.add_argument("--comm", required=True, help="the process's command name (its prefix)")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--skip-last", type=float, default=0.6, help="seconds left out at the end")
    args = ap.parse_args()
    by_cpu = collections.defaultdict(list)
    for s in samples(args.script):
        by_cpu[s[0]].append(s)
    if len(by_cpu) != 2:
        raise SystemExit(f"{args.script}: samples of {len(by_cpu)} CPUs, this reads a 2-core profile")
    times = {c: [s[1] for s in v] for c, v in by_cpu.items()}
    end = max(t[-1] for t in times.values()) - args.skip_last
    ours, alone, threads = 0, collections.Counter(), collections.Counter()
    for cpu, rows in by_cpu.items():
        other = next(c for c in by_cpu if c != cpu)
        for _, t, comm, tid, stack in rows:
            if t > end or not comm.startswith(args.comm):
                continue
            ours += 1
            i = bisect.bisect_left(times[other], t)
            j = min((k for k in (i - 1, i) if 0 <= k < len(times[other])), key=lambda k: abs(times[other][k] - t))
            near = by_cpu[other][j]
            if not (near[2].startswith("swapper") and abs(near[1] - t) < 0.003):
                continue
            threads[tid] += 1
            frames = [short(s, 45) for s in stack if any(k in s for k in FRAMES)]
            leaf = short(stack[0], 40) if stack else "?"
            alone[leaf + " :: " + " | ".join(frames[:4])] += 1
    total = sum(alone.values())
    print(f"{ours} samples of {args.comm}, {total} alone ({100 * total / max(ours, 1):.1f} %)")
    print("alone by thread:", dict(threads))
    for sig, n in alone.most_common(args.top):
        print(n, sig)


if __name__ == "__main__":
    main()
