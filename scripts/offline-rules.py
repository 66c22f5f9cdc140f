#!/usr/bin/env python3
"""Offline alarm rules: the shipped detector's rule recomputed from a run's records, and the
variants of README rows 47-62 calibrated the same way on the same records.

A run is what `rafail demo --out RUN` writes (one seed, or `RUN/seed-N/` for several): per task
the training report (`<task>/training-report/report.json`, whose `calibration_traces` are the
held-out records the deployed threshold was calibrated on) and the rollouts' records
(`report/steps.csv`, `report/episodes.csv`; or `<task>/eval/` as `rafail eval --out` writes).
Nothing is retrained: each rule replays the recorded scores, importances and progress, so a
variant takes seconds instead of a `rafail demo`.

    offline-rules.py RUN [RUN ...]                  the shipped rule, per seed and task, pooled
    offline-rules.py RUN --check                    ... and fail unless it is the detector's own
    offline-rules.py RUN --rule persistence --ticks 5
    offline-rules.py RUN --rule stall-rule --tasks pouring
    offline-rules.py RUN --ceiling                  oracle thresholds and AUROC (a diagnostic)

The shipped rule (task-specs, `combine = "sum"`, `calibration = "detector"`): per relationship
the gated score (`gate_mode`, `theta_imp`) averaged over `evidence_ticks` (0 added while
unobserved), over its scale `c_k`, summed; plus the progress drop below the episode's peak over
the held-out demonstrations' largest drop `D` (leave-one-out in calibration) when
`progress_regression` is on; the alarm when the sum exceeds the conformal quantile `theta` of
the held-out episodes' maxima. Other spec settings are refused with the reason.

Standard library only (Python 3.8+; `tomllib` when present, else the spec's flat [detection]
table is read line by line).
"""
import argparse
import collections
import csv
import json
import math
import os
import struct
import sys

TASKS = ("pickplace", "pouring", "uprighting")
RULES = ("shipped", "heldout-units", "progress-band", "cusum", "unobserved-share",
         "persistence", "stall-share", "stall-rule", "unseen", "end-check", "importance-hold",
         "drop-rule")
# Relative distance from theta within which an f32 runtime and this f64 replay may disagree.
ROUNDING = 1e-4
F32_MIN_POSITIVE = 2.0 ** -126


class Refused(Exception):
    """An input this tool cannot replay exactly; the message says why."""


# ----------------------------------------------------------------------------- inputs

def read_detection(spec_path):
    """The [detection] table of a task spec, with the parser's defaults for absent keys."""
    try:
        text = open(spec_path, encoding="utf-8").read()
    except OSError as e:
        raise Refused(f"{spec_path}: {e.strerror}")
    try:
        import tomllib
        table = tomllib.loads(text).get("detection", {})
    except ImportError:
        table = _flat_table(text, "detection")
    defaults = {"gate_mode": "gate", "theta_imp": 0.5, "alpha": 0.1, "persistence_ticks": 1,
                "evidence_ticks": 1, "progress_regression": False, "monotone_progress": False,
                "calibration": "relationship", "combine": "max"}
    return {k: table.get(k, v) for k, v in defaults.items()}


def _flat_table(text, name):
    """`key = value` lines of `[name]` (strings, booleans, numbers), comments dropped."""
    table, inside = {}, False
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("["):
            inside = line == f"[{name}]"
        elif inside and "=" in line:
            key, value = (x.strip() for x in line.split("=", 1))
            if value.startswith('"'):
                table[key] = value.strip('"')
            elif value in ("true", "false"):
                table[key] = value == "true"
            else:
                table[key] = float(value) if "." in value else int(value)
    return table


def check_supported(task, det, report):
    """Refuses what the replay does not implement, naming the setting."""
    wanted = {"combine": "sum", "calibration": "detector", "persistence_ticks": 1,
              "monotone_progress": False}
    for key, value in wanted.items():
        if det[key] != value:
            raise Refused(f"{task}: detection.{key} = {det[key]!r}; this replay implements "
                          f"{key} = {value!r} (the shipped rule)")
    if det["gate_mode"] not in ("gate", "weight", "none"):
        raise Refused(f"{task}: unknown detection.gate_mode {det['gate_mode']!r}")
    for key in ("calibration_traces", "fold_scales", "scales", "alpha", "detector_threshold"):
        if report.get(key) is None:
            raise Refused(f"{task}: the training report has no {key!r} (train with "
                          "split.method = \"cross-fit\" and the detector calibration rule)")
    if any("tick_progress" in step for trace in report["calibration_traces"] for step in trace):
        raise Refused(f"{task}: the held-out records hold progress (monotone_progress); this "
                      "replay implements each tick's own progress")
    if any(c.get("ungated_fallback") for c in report.get("calibration", [])):
        raise Refused(f"{task}: the threshold fell back to the ungated statistic (nothing passed "
                      "the gate); this replay implements the gated one")
    if report.get("combine") not in (None, "sum") or report.get("calibration_rule") not in (None, "detector"):
        raise Refused(f"{task}: the training report was calibrated with combine = "
                      f"{report.get('combine')!r}, rule {report.get('calibration_rule')!r}")


Step = collections.namedtuple("Step", "progress observed score importance")


def _float(text):
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_rollouts(steps_csv, episodes_csv, task, method, names):
    """The rollouts' per-step records (relationships in the order of `names`, the training
    report's) and, per episode, (success, mode, the detector's verdict)."""
    by_episode = collections.defaultdict(lambda: collections.defaultdict(dict))
    with open(steps_csv, newline="") as f:
        for row in csv.DictReader(f):
            if row["task"] == task:
                by_episode[int(row["episode"])][int(row["step"])][row["relationship"]] = row
    episodes = {}
    for episode, steps in by_episode.items():
        seq = []
        for step in sorted(steps):
            if set(steps[step]) != set(names):
                raise Refused(f"{steps_csv}: {task} episode {episode} step {step} has relationships "
                              f"{sorted(steps[step])}, the training report {names}")
            rels = [steps[step][name] for name in names]
            seq.append(Step(_float(rels[0]["progress"]), [r["observed"] == "true" for r in rels],
                            [_float(r["score"]) for r in rels], [_float(r["importance"]) for r in rels]))
        episodes[episode] = seq
    outcomes = {}
    with open(episodes_csv, newline="") as f:
        for row in csv.DictReader(f):
            if row["task"] == task and row["method"] == method:
                outcomes[int(row["episode"])] = (row["success"] == "true", row["mode"],
                                                 row["predicted_failure"] == "true")
    missing = sorted(set(episodes) - set(outcomes))
    if missing:
        raise Refused(f"{task}: episodes {missing[:5]} have steps but no {method!r} row in {episodes_csv}")
    return episodes, outcomes


TaskRun = collections.namedtuple("TaskRun", "seed task det report traces episodes outcomes")


def discover(run, specs):
    """Every (seed, task) with a training report under `run`, as TaskRun."""
    seeds = sorted(d for d in os.listdir(run) if d.startswith("seed-") and os.path.isdir(os.path.join(run, d)))
    found = []
    for seed in seeds or ["."]:
        base = os.path.normpath(os.path.join(run, seed))
        for task in TASKS:
            report_path = os.path.join(base, task, "training-report", "report.json")
            if not os.path.isfile(report_path):
                continue
            records = os.path.join(base, "report")
            if not os.path.isfile(os.path.join(records, "steps.csv")):
                records = os.path.join(base, task, "eval")
            steps_csv, episodes_csv = (os.path.join(records, n) for n in ("steps.csv", "episodes.csv"))
            for path in (steps_csv, episodes_csv):
                if not os.path.isfile(path):
                    raise Refused(f"{path}: missing (run `rafail eval` or `rafail demo` first)")
            report = json.load(open(report_path))
            det = read_detection(os.path.join(specs, f"{task}.toml"))
            check_supported(task, det, report)
            traces = [[Step(t["progress"] if t["progress"] is not None else math.nan, t["observed"],
                            [math.nan if x is None else x for x in t["score"]],
                            [math.nan if x is None else x for x in t["importance"]]) for t in tr]
                      for tr in report["calibration_traces"]]
            if det["progress_regression"] != (report.get("progress_threshold") is not None):
                print(f"offline-rules: note: {base} {task}: the training report was calibrated "
                      f"{'without' if det['progress_regression'] else 'with'} a progress threshold; "
                      f"replaying {os.path.join(specs, task + '.toml')}'s rule (progress_regression = "
                      f"{str(det['progress_regression']).lower()}), not the detector's own",
                      file=sys.stderr)
            method = "RAFAIL (no gate)" if det["gate_mode"] == "none" else f"RAFAIL ({det['gate_mode']})"
            names = [c["name"] for c in report["calibration"]]
            episodes, outcomes = read_rollouts(steps_csv, episodes_csv, task, method, names)
            label = os.path.normpath(run) if seed == "." else os.path.join(os.path.normpath(run), seed)
            found.append(TaskRun(label,
                                 task, det, report, traces, episodes, outcomes))
    if not found:
        raise Refused(f"{run}: no <task>/training-report/report.json (a `rafail demo --out` directory?)")
    return found


# ----------------------------------------------------------------------------- series

def gated(det, importance, score):
    mode = det["gate_mode"]
    if mode == "weight":
        return importance * score
    if mode == "gate":
        return score if importance > det["theta_imp"] else 0.0
    return score


def summed_series(steps, scales, det):
    """sum_k e_k(t) / c_k: each relationship's averaged gated score, 0 where unobserved."""
    n = det["evidence_ticks"]
    evidence = [0.0] * len(scales)
    out = []
    for s in steps:
        total = 0.0
        for k, c in enumerate(scales):
            x = gated(det, s.importance[k], s.score[k]) if s.observed[k] else 0.0
            if math.isnan(x):
                continue
            evidence[k] = x if n <= 1 else evidence[k] + (x - evidence[k]) / n
            if s.observed[k] and not math.isnan(evidence[k]):
                total += evidence[k] / c
        out.append(total)
    return out


def progress_average(steps, n):
    """The progress moving average (started at the first tick's value; NaN changes nothing)."""
    average, out = None, []
    for s in steps:
        p = s.progress
        if not math.isnan(p):
            average = p if average is None or n <= 1 else average + (p - average) / n
        out.append(average)
    return out


def drops(steps, n):
    """The progress average below its running maximum (the runtime's ProgressRegression)."""
    peak, out = None, []
    for a in progress_average(steps, n):
        if a is not None:
            peak = a if peak is None else max(peak, a)
        out.append(0.0 if peak is None else peak - a)
    return out


def stalls(steps, n, delta):
    """Ticks since the progress average last rose more than `delta` above its level then."""
    level, since, out = None, 0, []
    for a in progress_average(steps, n):
        if a is not None and (level is None or a > level + delta):
            level, since = a, 0
        else:
            since += 1
        out.append(since)
    return out


def stall_unit(tr, delta):
    """The held-out demonstrations' largest stall, leave-one-out (rows 57-58)."""
    n = tr.det["evidence_ticks"]
    return leave_one_out([max(stalls(t, n, delta)) for t in tr.traces])


def unseen_runs(steps):
    """Per tick, per relationship, the current run of unobserved ticks."""
    run, out = None, []
    for s in steps:
        run = [0 if o else r + 1 for o, r in zip(s.observed, run or [0] * len(s.observed))]
        out.append(run)
    return out


def final_peak(steps, n):
    peaks = [a for a in progress_average(steps, n) if a is not None]
    return max(peaks) if peaks else math.nan


# ----------------------------------------------------------------------------- rules

def quantile(values, alpha):
    """The ceil((n+1)(1-alpha))-th smallest value, clamped to the largest (alpha as the f32 the
    bundle keeps, so the rank is the runtime's `quantile_rank`)."""
    alpha = struct.unpack("f", struct.pack("f", alpha))[0]
    n = len(values)
    x = (n + 1) * (1 - alpha)
    rank = int(round(x)) if abs(x - round(x)) < 1e-9 else math.ceil(x)
    return sorted(values)[min(rank, n) - 1]


def leave_one_out(values):
    """unit(i): the largest of the values other than the i-th (all of them for i None)."""
    def unit(i):
        rest = [v for j, v in enumerate(values) if j != i] if len(values) > 1 else values
        return max(max(rest, default=0.0), F32_MIN_POSITIVE)
    return unit


def windowed_min(series, k):
    return [min(series[t - k + 1:t + 1]) if t + 1 >= k else -math.inf for t in range(len(series))]


class Rule:
    """A detector statistic calibrated on the held-out records: `fit` returns theta and the
    statistic a rollout is scored with; the alarm is any tick above theta."""

    def __init__(self, args):
        self.args = args

    def base(self, tr, i, steps, scales):
        """The shipped statistic: the sum, plus the drop share with progress_regression."""
        series = summed_series(steps, scales, tr.det)
        if tr.det["progress_regression"]:
            unit = self.drop_unit(i)
            series = [s + d / unit for s, d in zip(series, drops(steps, tr.det["evidence_ticks"]))]
        return series

    def prepare(self, tr):
        n = tr.det["evidence_ticks"]
        self.drop_unit = leave_one_out([max(drops(t, n), default=0.0) for t in tr.traces])

    def statistic(self, tr, i, steps, scales):
        return self.base(tr, i, steps, scales)

    def fit(self, tr):
        self.prepare(tr)
        folds = tr.report["fold_scales"]
        maxima = [max(self.statistic(tr, i, t, folds[i]), default=0.0) for i, t in enumerate(tr.traces)]
        theta = quantile(maxima, tr.report["alpha"])
        return theta, lambda steps: self.statistic(tr, None, steps, tr.report["scales"])


def relationship_maxima(steps, scales, det):
    """Per relationship, the episode's largest averaged gated score over its scale."""
    n = det["evidence_ticks"]
    evidence, top = [0.0] * len(scales), [0.0] * len(scales)
    for s in steps:
        for k, c in enumerate(scales):
            x = gated(det, s.importance[k], s.score[k]) if s.observed[k] else 0.0
            if math.isnan(x):
                continue
            evidence[k] = x if n <= 1 else evidence[k] + (x - evidence[k]) / n
            if s.observed[k]:
                top[k] = max(top[k], evidence[k] / c)
    return top


def nearest_rank(values, q):
    values = sorted(values)
    return values[min(len(values) - 1, max(0, math.ceil(q * len(values)) - 1))]


class HeldoutUnits(Rule):
    """Row 47: each share over `f_k`, the `--quantile` of the relationship's own episode maxima
    over the other calibration episodes (leave-one-out), floored at `--floor`."""

    def prepare(self, tr):
        super().prepare(tr)
        folds = tr.report["fold_scales"]
        self.maxima = [relationship_maxima(t, folds[i], tr.det) for i, t in enumerate(tr.traces)]

    def factors(self, i):
        others = [m for j, m in enumerate(self.maxima) if j != i] or self.maxima
        return [max(nearest_rank([m[k] for m in others], self.args.quantile), self.args.floor, 1e-3)
                for k in range(len(others[0]))]

    def base(self, tr, i, steps, scales):
        return super().base(tr, i, steps, [c * f for c, f in zip(scales, self.factors(i))])


class ProgressBand(Rule):
    """Row 48: the shipped statistic over a band on the progress axis (FAIL-Detect's CP band
    indexed by the 5-tick progress average instead of time): `y / mu(p)` (`--band ratio`) or
    `(y - mu(p)) / s(p)` (`--band z`), mu and s per `--bins` bin (a bin with fewer than 20 ticks
    takes the pooled ones) or Gaussian-kernel smoothed (`--kernel H`, on a 51-point grid), from
    the other calibration episodes (leave-one-out); s floored at 0.1 of its mean."""

    GRID = 51

    def series(self, tr, i, steps, scales):
        keys = progress_average(steps, tr.det["evidence_ticks"])
        return [(min(1.0, max(0.0, p if p is not None else 0.0)), y)
                for p, y in zip(keys, Rule.statistic(self, tr, i, steps, scales))]

    def band(self, points):
        ys = [y for _, y in points]
        mean = sum(ys) / len(ys)
        spread = (sum((y - mean) ** 2 for y in ys) / len(ys)) ** 0.5
        if self.args.kernel > 0:
            cells = []
            for g in range(self.GRID):
                at = g / (self.GRID - 1)
                w = [math.exp(-0.5 * ((p - at) / self.args.kernel) ** 2) for p, _ in points]
                total = sum(w)
                if total <= 1e-9:
                    cells.append((1.0, 1.0))
                    continue
                m = sum(wi * y for wi, (_, y) in zip(w, points)) / total
                v = sum(wi * y * y for wi, (_, y) in zip(w, points)) / total - m * m
                cells.append((m, max(v, 0.0) ** 0.5))
            floor = 0.1 * sum(sd for _, sd in cells) / len(cells)
        else:
            binned = [[] for _ in range(self.args.bins)]
            for p, y in points:
                binned[min(self.args.bins - 1, int(p * self.args.bins))].append(y)
            cells = []
            for b in binned:
                if len(b) < 20:
                    cells.append((mean, spread))
                    continue
                m = sum(b) / len(b)
                cells.append((m, (sum((y - m) ** 2 for y in b) / len(b)) ** 0.5))
            floor = 0.1 * spread
        return [(m, max(sd, floor)) for m, sd in cells]

    def normalised(self, series, band):
        out = []
        for p, y in series:
            if self.args.kernel > 0:
                m, sd = band[int(round(p * (self.GRID - 1)))]
            else:
                m, sd = band[min(self.args.bins - 1, int(p * self.args.bins))]
            out.append((y - m) / sd if self.args.band == "z" else y / max(m, 1e-6))
        return out

    def fit(self, tr):
        self.prepare(tr)
        folds = tr.report["fold_scales"]
        held = [self.series(tr, i, t, folds[i]) for i, t in enumerate(tr.traces)]
        maxima = []
        for i, ser in enumerate(held):
            band = self.band([x for j, other in enumerate(held) if j != i for x in other])
            maxima.append(max(self.normalised(ser, band)))
        theta = quantile(maxima, tr.report["alpha"])
        band = self.band([x for ser in held for x in ser])
        return theta, lambda steps: self.normalised(
            self.series(tr, None, steps, tr.report["scales"]), band)


class Cusum(Rule):
    """Row 51: each relationship's average replaced by a CUSUM of its gated share,
    `S_k = max(0, S_k + g_k / c_k - kappa)`, summed over `--scale`, plus the drop share."""

    def base(self, tr, i, steps, scales):
        total, out = [0.0] * len(scales), []
        for s in steps:
            for k, c in enumerate(scales):
                x = gated(tr.det, s.importance[k], s.score[k]) / c if s.observed[k] else 0.0
                if not math.isnan(x):
                    total[k] = max(0.0, total[k] + x - self.args.kappa)
            out.append(sum(total) / self.args.scale)
        if tr.det["progress_regression"]:
            unit = self.drop_unit(i)
            out = [a + d / unit for a, d in zip(out, drops(steps, tr.det["evidence_ticks"]))]
        return out


class UnobservedShare(Rule):
    """Row 52: plus, per relationship, its importance averaged over `--ticks` on the ticks it is
    unobserved, over the others' largest (leave-one-out, floored at 0.05); summed or the largest
    (`--combine`)."""

    def unobserved(self, steps):
        u, out = None, []
        for s in steps:
            u = [x + ((r if not o else 0.0) - x) / self.args.ticks
                 for x, r, o in zip(u or [0.0] * len(s.observed), s.importance, s.observed)]
            out.append(u)
        return out

    def prepare(self, tr):
        super().prepare(tr)
        self.maxima = [[max(x) for x in zip(*self.unobserved(t))] for t in tr.traces]

    def statistic(self, tr, i, steps, scales):
        others = [m for j, m in enumerate(self.maxima) if j != i] or self.maxima
        units = [max(max(m[k] for m in others), 0.05) for k in range(len(others[0]))]
        pick = sum if self.args.combine == "sum" else max
        return [a + pick(x / unit for x, unit in zip(u, units))
                for a, u in zip(self.base(tr, i, steps, scales), self.unobserved(steps))]


class Persistence(Rule):
    """Row 56: the statistic held for `--ticks` consecutive ticks (their minimum)."""

    def statistic(self, tr, i, steps, scales):
        return windowed_min(self.base(tr, i, steps, scales), self.args.ticks)


class StallShare(Rule):
    """Row 57: plus `--weight` x the progress stall over the held-out largest (leave-one-out)."""

    def prepare(self, tr):
        super().prepare(tr)
        self.stall_unit = stall_unit(tr, self.args.delta)

    def statistic(self, tr, i, steps, scales):
        unit = self.stall_unit(i)
        st = stalls(steps, tr.det["evidence_ticks"], self.args.delta)
        return [a + self.args.weight * b / unit for a, b in zip(self.base(tr, i, steps, scales), st)]


class MaxWithShipped(Rule):
    """A second statistic in units of the shipped theta, `max(sum, theta_sum x extra)`,
    calibrated again on the held-out records (rows 58-59)."""

    def extra(self, tr, i, steps):
        raise NotImplementedError

    def fit(self, tr):
        theta0, _ = Rule.fit(self, tr)
        self.theta0 = theta0
        return Rule.fit(self, tr)

    def prepare(self, tr):
        Rule.prepare(self, tr)
        self.prepare_extra(tr)

    def statistic(self, tr, i, steps, scales):
        base = self.base(tr, i, steps, scales)
        if not hasattr(self, "theta0"):
            return base
        return [max(a, self.theta0 * b) for a, b in zip(base, self.extra(tr, i, steps))]


class StallRule(MaxWithShipped):
    """Row 58: the progress stall over the held-out largest (leave-one-out) as a rule of its own."""

    def prepare_extra(self, tr):
        self.stall_unit = stall_unit(tr, self.args.delta)

    def extra(self, tr, i, steps):
        unit = self.stall_unit(i)
        return [b / unit for b in stalls(steps, tr.det["evidence_ticks"], self.args.delta)]


class UnseenRule(MaxWithShipped):
    """Row 59: a relationship every held-out demonstration sees, unseen for longer than in any
    of them (its longest unobserved run, leave-one-out)."""

    def prepare_extra(self, tr):
        r = len(tr.report["scales"])
        runs = [unseen_runs(t) for t in tr.traces]
        self.seen = [k for k in range(r) if all(any(s.observed[k] for s in t) for t in tr.traces)]
        self.units = {k: leave_one_out([max(x[k] for x in rs) for rs in runs]) for k in self.seen}

    def extra(self, tr, i, steps):
        return [max([run[k] / max(1.0, self.units[k](i)) for k in self.seen] or [0.0])
                for run in unseen_runs(steps)]


class EndCheck(Rule):
    """Row 60: the shipped rule, or an episode ending below every held-out demonstration's
    progress peak (not a statistic over time: applied on the episode's last tick)."""

    def fit(self, tr):
        theta, score = Rule.fit(self, tr)
        n = tr.det["evidence_ticks"]
        lowest = min(final_peak(t, n) for t in tr.traces)
        def scored(steps):
            series = score(steps)
            if final_peak(steps, n) < lowest:
                series = series[:-1] + [math.inf]
            return series
        return theta, scored


class ImportanceHold(Rule):
    """Row 61: each relationship's importance held at its largest over the last `--ticks`."""

    def base(self, tr, i, steps, scales):
        return super().base(tr, i, held_importance(steps, self.args.ticks), scales)


def held_importance(steps, ticks):
    out = []
    for t, s in enumerate(steps):
        window = steps[max(0, t - ticks + 1):t + 1]
        out.append(s._replace(importance=[max(w.importance[k] for w in window)
                                          for k in range(len(s.importance))]))
    return out


class DropRule(MaxWithShipped):
    """Row 62: the progress drop over the held-out largest as a rule of its own beside the sum
    (which keeps it as a share), `max(sum, theta_sum x drop / D)`, recalibrated."""

    def prepare_extra(self, tr):
        pass

    def extra(self, tr, i, steps):
        unit = self.drop_unit(i)
        return [d / unit for d in drops(steps, tr.det["evidence_ticks"])]


RULE_CLASSES = {"shipped": Rule, "heldout-units": HeldoutUnits, "progress-band": ProgressBand,
                "cusum": Cusum, "unobserved-share": UnobservedShare, "persistence": Persistence, "stall-share": StallShare,
                "stall-rule": StallRule, "unseen": UnseenRule, "end-check": EndCheck,
                "importance-hold": ImportanceHold, "drop-rule": DropRule}


# ----------------------------------------------------------------------------- evaluation

def balanced_accuracy(c):
    p, n = c["tp"] + c["fn"], c["fp"] + c["tn"]
    if p == 0 or n == 0:
        return math.nan
    return 100 * (c["tp"] / p + c["tn"] / n) / 2


def score_task(tr, rule):
    theta, score = rule.fit(tr)
    counts, maxima = collections.Counter(), {}
    for episode, steps in tr.episodes.items():
        success, mode, _ = tr.outcomes[episode]
        m = max(score(steps), default=-math.inf)
        maxima[episode] = m
        alarm = m > theta
        counts[("fp" if success else "tp") if alarm else ("tn" if success else "fn")] += 1
        if success and mode == "harmless":
            counts["harmless"] += 1
            counts["harmless_fp"] += alarm
    return theta, counts, maxima


def check(tr, rule, theta, maxima):
    """Problems where the replay of the shipped rule is not the detector's record."""
    problems = []
    recorded = tr.report["detector_threshold"]
    if abs(theta - recorded) > ROUNDING * abs(recorded):
        problems.append(f"theta {theta:.7g}, the training report's {recorded:.7g}")
    if tr.det["progress_regression"]:
        expected, recorded = theta * rule.drop_unit(None), tr.report.get("progress_threshold")
        if recorded is None or abs(expected - recorded) > ROUNDING * abs(recorded):
            problems.append(f"progress threshold {expected:.7g}, the training report's {recorded}")
    for episode, m in sorted(maxima.items()):
        verdict = tr.outcomes[episode][2]
        if (m > theta) != verdict and abs(m - theta) > ROUNDING * abs(theta):
            problems.append(f"episode {episode}: replayed maximum {m:.6g} against theta {theta:.6g}, "
                            f"the detector {'alarmed' if verdict else 'did not alarm'}")
    return problems


def auroc(maxima, outcomes):
    pos = [m for e, m in maxima.items() if not outcomes[e][0]]
    neg = [m for e, m in maxima.items() if outcomes[e][0]]
    if not pos or not neg:
        return math.nan
    return sum((p > q) + 0.5 * (p == q) for p in pos for q in neg) / (len(pos) * len(neg))


def oracle_counts(maxima, outcomes):
    """The confusion counts at the threshold that maximises this task's balanced accuracy."""
    best = None
    for t in sorted(set(maxima.values())) + [-math.inf]:
        c = collections.Counter()
        for e, m in maxima.items():
            success = outcomes[e][0]
            c[("fp" if success else "tp") if m > t else ("tn" if success else "fn")] += 1
        ba = balanced_accuracy(c)
        if best is None or ba > best[0]:
            best = (ba, c)
    return best[1]


def main(argv=None):
    here = os.path.dirname(os.path.abspath(__file__))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="`rafail demo --out` directories")
    parser.add_argument("--rule", choices=RULES, default="shipped")
    parser.add_argument("--tasks", default=",".join(TASKS),
                        help="tasks the rule applies to; the others keep the shipped rule")
    parser.add_argument("--ticks", type=int, default=5,
                        help="persistence: consecutive ticks; importance-hold: the window; "
                             "unobserved-share: the average's time constant")
    parser.add_argument("--quantile", type=float, default=1.0, help="heldout-units: quantile of the maxima")
    parser.add_argument("--floor", type=float, default=1.0, help="heldout-units: smallest unit")
    parser.add_argument("--bins", type=int, default=3, help="progress-band: progress bins")
    parser.add_argument("--kernel", type=float, default=0.0,
                        help="progress-band: Gaussian bandwidth in progress (0: bins)")
    parser.add_argument("--band", choices=("ratio", "z"), default="ratio", help="progress-band: form")
    parser.add_argument("--kappa", type=float, default=1.5, help="cusum: the allowance per tick")
    parser.add_argument("--scale", type=float, default=20.0, help="cusum: the sum's divisor")
    parser.add_argument("--combine", choices=("sum", "max"), default="max",
                        help="unobserved-share: over the relationships")
    parser.add_argument("--weight", type=float, default=1.0, help="stall-share: weight of the share")
    parser.add_argument("--delta", type=float, default=0.0,
                        help="stall: the rise of the progress average that ends a stall")
    parser.add_argument("--specs", default=os.path.normpath(os.path.join(here, "..", "task-specs")),
                        help="task-spec directory the run was built with")
    parser.add_argument("--check", action="store_true",
                        help="fail unless the shipped rule replays the detector's thresholds and verdicts")
    parser.add_argument("--ceiling", action="store_true",
                        help="also each task's oracle threshold (chosen on the rollouts) and AUROC")
    args = parser.parse_args(argv)
    if args.ticks < 1 or args.bins < 1 or min(args.weight, args.delta, args.kernel, args.kappa) < 0:
        parser.error("--ticks and --bins must be >= 1; --weight, --delta, --kernel, --kappa >= 0")
    if not 0 < args.quantile <= 1 or args.scale <= 0:
        parser.error("--quantile must be in (0, 1], --scale > 0")
    if args.check and args.rule != "shipped":
        parser.error("--check replays the shipped rule; leave --rule out")
    chosen = set(args.tasks.split(","))
    if not chosen <= set(TASKS):
        parser.error(f"--tasks: unknown {sorted(chosen - set(TASKS))}; tasks are {', '.join(TASKS)}")
    try:
        runs = [tr for run in args.runs for tr in discover(run, args.specs)]
    except (Refused, OSError, ValueError, KeyError, TypeError, IndexError) as e:
        print(f"offline-rules: {e}", file=sys.stderr)
        return 2
    per_seed = collections.OrderedDict()
    oracle = collections.OrderedDict()
    lines, problems = [], []
    for tr in runs:
        name = args.rule if tr.task in chosen else "shipped"
        rule = RULE_CLASSES[name](args)
        try:
            theta, counts, maxima = score_task(tr, rule)
        except (ValueError, KeyError, TypeError, IndexError) as e:
            print(f"offline-rules: {tr.seed} {tr.task}: malformed records ({e!r})", file=sys.stderr)
            return 2
        per_seed.setdefault(tr.seed, collections.Counter()).update(counts)
        line = (f"  {tr.seed:>8} {tr.task:<11} {name:<12} BA {balanced_accuracy(counts):5.1f}  "
                f"TP {counts['tp']:3} FN {counts['fn']:3} FP {counts['fp']:3} TN {counts['tn']:3}  theta {theta:.4g}")
        if args.ceiling:
            oc = oracle_counts(maxima, tr.outcomes)
            oracle.setdefault(tr.seed, collections.Counter()).update(oc)
            line += f"  AUROC {auroc(maxima, tr.outcomes):.3f}  oracle BA {balanced_accuracy(oc):5.1f}"
        lines.append(line)
        if name == "shipped":
            found = check(tr, rule, theta, maxima)
            problems += [f"{tr.seed} {tr.task}: {p}" for p in found]
            if found and not args.check:
                print(f"offline-rules: note: {tr.seed} {tr.task}: the replay of the shipped rule is "
                      "not this run's detector (another spec or build?); --check lists why",
                      file=sys.stderr)
    total = sum(per_seed.values(), collections.Counter())
    bas = [balanced_accuracy(c) for c in per_seed.values()]
    applied = sorted(chosen & {tr.task for tr in runs}) or ["none of the run's tasks"]
    print(f"rule {args.rule} on {', '.join(applied)}: mean {sum(bas) / len(bas):.1f} "
          f"({' / '.join(f'{b:.1f}' for b in bas)}) pooled over tasks per seed; "
          f"TPR {100 * total['tp'] / max(1, total['tp'] + total['fn']):.1f} "
          f"FPR {100 * total['fp'] / max(1, total['fp'] + total['tn']):.1f} "
          f"harmless {total['harmless_fp']}/{total['harmless']}")
    if args.ceiling:
        obas = [balanced_accuracy(c) for c in oracle.values()]
        print(f"oracle thresholds per task (a diagnostic, not a detector): mean {sum(obas) / len(obas):.1f} "
              f"({' / '.join(f'{b:.1f}' for b in obas)})")
    print("\n".join(lines))
    if args.check:
        if problems:
            print("the replay is not the detector's record:\n  " + "\n  ".join(problems), file=sys.stderr)
            return 1
        print(f"check: the shipped rule replays the detector's thresholds and all "
              f"{sum(len(tr.episodes) for tr in runs)} verdicts (within {ROUNDING:g} of theta)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:
        # A closed stdout (`| head`) ends the run quietly.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
