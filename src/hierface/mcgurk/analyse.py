"""Analyse a McGurk experiment database (thesis Sec. 12.4).

Codes every trial response under both schemes (:mod:`hierface.mcgurk.coding`), then reports

* per-participant totals (Figs 12.2 and 12.3);
* the mean number of McGurk responses per video type x size with 2 s.e. error bars (Fig. 12.4,
  *Any* scheme) and the mean McGurk / Audio / Other numbers with 1 s.e. (Fig. 12.5, *Expected*);
* a two-way repeated-measures ANOVA (type x size) of each participant's McGurk count per cell;
* per-tuple normalised McGurk and Audio responses for synthetic and real videos at one size
  (the largest by default; Figs 12.6 and 12.7);
* the end-question tallies and replay use;
* responses no tuple list mentions, so the coding lists can be reviewed.

Only participants who answered every trial enter the cell means and the ANOVA (a repeated-measures
design needs every cell); everyone appears in the per-participant totals.
"""

from __future__ import annotations

import csv
import logging
import os
import sqlite3
import math
from collections import Counter
from pathlib import Path

import numpy as np

from hierface.errors import InputFileError, SpecError
from hierface.io.files import atomic_path, write_json
from hierface.mcgurk.coding import ANY, CATEGORIES, EXPECTED, SCHEME_TITLES, code_response
from hierface.mcgurk.server import QUESTIONS
from hierface.mcgurk.stats import mean_se, rm_anova_2way
from hierface.mcgurk.tuples import TupleSet, normalise_response

log = logging.getLogger(__name__)

TYPE_ORDER = ("real", "synthetic")


def _size_key(s: str) -> tuple[int, str]:
    try:
        w, h = s.lower().split("x")
        return int(w) * int(h), s
    except ValueError:
        return 0, s


def read_database(db: str | os.PathLike) -> dict:
    """Read the trials, participants and end questions of an experiment database (read-only)."""
    p = Path(db)
    if not p.is_file():
        raise InputFileError(f"{p}: database not found; give the --db file `hierface mcgurk serve` wrote")
    try:
        conn = sqlite3.connect(f"file:{p.resolve()}?mode=ro", uri=True)
        try:
            trials = conn.execute(
                "SELECT r.participant_id, r.position, r.stimulus_id, s.tuple_id, s.type, s.size, r.response, "
                "r.plays, r.elapsed_ms FROM responses r JOIN stimuli s ON s.id = r.stimulus_id "
                "WHERE r.phase = 'trial' ORDER BY r.participant_id, r.position").fetchall()
            parts = conn.execute("SELECT id, created_at, n_trials, finished_at FROM participants "
                                 "ORDER BY created_at, id").fetchall()
            stimuli = conn.execute("SELECT id, tuple_id, type, size FROM stimuli WHERE phase = 'trial'").fetchall()
            questions = conn.execute("SELECT * FROM questions").fetchall()
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise InputFileError(f"{p}: not a McGurk experiment database ({exc})") from None
    return {"trials": trials, "participants": parts, "stimuli": stimuli, "questions": questions}


def analyse(db: str | os.PathLike, tuples: TupleSet, out: str | os.PathLike, *, tuple_size: str | None = None,
            plots: bool = True) -> dict:
    """Code, count and test; write ``results.json``, ``coded_responses.csv``, ``report.md`` and plots.

    Parameters
    ----------
    db : experiment database
    tuples : the tuple set whose accepted-response lists code the answers (may be extended after
        the experiment; the tuple ids must match the database's)
    out : output directory
    tuple_size : size for the per-tuple figures (default the largest)
    plots : write the PNG figures

    Returns
    -------
    dict, the content of ``results.json``.
    """
    data = read_database(db)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by_id = tuples.by_id()
    stim_tuples = sorted({s[1] for s in data["stimuli"]})
    missing = [t for t in stim_tuples if t not in by_id]
    if missing:
        raise SpecError(f"the database's tuples {', '.join(missing)} are not in {tuples.path}; analyse with the "
                        "tuple file the stimuli were built from")
    if not data["trials"]:
        raise InputFileError(f"{db}: no trial has been answered yet")
    types = [t for t in TYPE_ORDER if any(s[2] == t for s in data["stimuli"])]
    sizes = sorted({s[3] for s in data["stimuli"]}, key=_size_key)
    tuple_ids = [t.id for t in tuples.tuples if t.id in stim_tuples]
    n_trials = len(data["stimuli"])

    coded = []
    for pid, pos, sid, tid, typ, size, resp, plays, elapsed in data["trials"]:
        t = by_id[tid]
        ca = code_response(t, resp, scheme=ANY)
        ce = code_response(t, resp, scheme=EXPECTED)
        coded.append({"participant_id": pid, "position": pos, "stimulus_id": sid, "tuple_id": tid, "type": typ,
                      "size": size, "response": resp, "normalised": normalise_response(resp), "plays": plays,
                      "elapsed_ms": elapsed, "any": ca.category, "any_listed": ca.listed,
                      "expected": ce.category, "expected_listed": ce.listed})

    pids = [p[0] for p in data["participants"] if any(c["participant_id"] == p[0] for c in coded)]
    label = {pid: f"P{i + 1}" for i, pid in enumerate(pids)}
    answered = Counter(c["participant_id"] for c in coded)
    complete = [p for p in pids if answered[p] == n_trials]

    # per-participant totals (Figs 12.2, 12.3)
    per_participant = []
    for pid in pids:
        mine = [c for c in coded if c["participant_id"] == pid]
        row = {"participant": label[pid], "participant_id": pid, "n_answered": len(mine),
               "complete": pid in complete, "replays": int(sum(max(0, (c["plays"] or 0) - 1) for c in mine))}
        for scheme in (ANY, EXPECTED):
            row[scheme] = {cat: sum(1 for c in mine if c[scheme] == cat) for cat in CATEGORIES[scheme] + ("blank",)}
        per_participant.append(row)

    # cell counts of complete participants
    cells: dict[str, dict[str, np.ndarray]] = {}
    for scheme in (ANY, EXPECTED):
        cells[scheme] = {}
        for cat in CATEGORIES[scheme]:
            y = np.zeros((len(complete), len(types), len(sizes)))
            for c in coded:
                if c["participant_id"] in complete and c[scheme] == cat:
                    y[complete.index(c["participant_id"]), types.index(c["type"]), sizes.index(c["size"])] += 1
            cells[scheme][cat] = y
    means = {}
    for scheme in (ANY, EXPECTED):
        means[scheme] = {}
        for cat, y in cells[scheme].items():
            if len(complete) >= 1:
                m, se = mean_se(y, axis=0) if len(complete) > 1 else (y.mean(axis=0), np.full(y.shape[1:], np.nan))
            else:
                m = se = np.full((len(types), len(sizes)), np.nan)
            means[scheme][cat] = {"mean": m.tolist(), "se": se.tolist()}

    anova: dict[str, dict | None] = {}
    anova_note = ""
    if len(types) < 2 or len(sizes) < 2:
        anova_note = "the two-way ANOVA needs two video types and at least two sizes"
    elif len(complete) < 2:
        anova_note = "the two-way ANOVA needs at least two participants who answered every trial"
    for scheme in (ANY, EXPECTED):
        if anova_note:
            anova[scheme] = None
            continue
        res = rm_anova_2way(cells[scheme]["mcgurk"], names=("type", "size"))
        anova[scheme] = {k: v.to_dict() | {"text": v.apa()} for k, v in res.items()}

    # per-tuple normalised responses at one size (Figs 12.6, 12.7; Any scheme)
    tsize = tuple_size or sizes[-1]
    if tsize not in sizes:
        raise InputFileError(f"no stimuli of size {tsize}; sizes in this experiment: {', '.join(sizes)}")
    per_tuple: dict[str, dict[str, dict[str, float]]] = {}
    for typ in types:
        per_tuple[typ] = {}
        for tid in tuple_ids:
            sel = [c for c in coded if c["type"] == typ and c["tuple_id"] == tid and c["size"] == tsize
                   and c["any"] != "blank"]
            n = len(sel)
            per_tuple[typ][tid] = {
                "n": n,
                "mcgurk": sum(c["any"] == "mcgurk" for c in sel) / n if n else float("nan"),
                "audio": sum(c["any"] == "audio" for c in sel) / n if n else float("nan"),
            }

    # end questions and replays
    q_tally = {}
    comments: list[dict] = []
    for i, (k, text) in enumerate(QUESTIONS):
        vals = [q[1 + 2 * i] for q in data["questions"]]
        q_tally[k] = {"question": text, "yes": vals.count("yes"), "no": vals.count("no")}
        comments += [{"question": k, "participant": label.get(q[0], q[0][:6]), "comment": q[2 + 2 * i]}
                     for q in data["questions"] if q[2 + 2 * i]]
    replay_users = sum(1 for r in per_participant if r["replays"] > 0)

    unlisted = {
        ANY: Counter((c["tuple_id"], c["normalised"]) for c in coded if c["any"] == "mcgurk" and not c["any_listed"]),
        EXPECTED: Counter((c["tuple_id"], c["normalised"]) for c in coded
                          if c["expected"] == "other" and not c["expected_listed"]),
    }

    results = {
        "database": str(db), "tuples_file": tuples.path, "types": types, "sizes": sizes, "tuples": tuple_ids,
        "n_trials_per_participant": n_trials, "n_participants": len(pids), "n_complete": len(complete),
        "participant_labels": label, "per_participant": per_participant, "cell_means": means,
        "cell_counts_mcgurk_any": cells[ANY]["mcgurk"].tolist(), "anova": anova, "anova_note": anova_note,
        "per_tuple_size": tsize, "per_tuple": per_tuple, "questions": q_tally, "question_comments": comments,
        "replay_users": replay_users,
        "unlisted": {s: [{"tuple_id": t, "response": r, "count": n} for (t, r), n in sorted(c.items())]
                     for s, c in unlisted.items()},
    }
    write_json(out / "results.json", _clean(results))
    _write_coded_csv(out / "coded_responses.csv", coded, label)
    figures = _plots(out, results, cells) if plots else {}
    results["figures"] = figures
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(_report(results), encoding="utf-8")
    results = _clean(results)
    write_json(out / "results.json", results)
    log.info("analysed %d responses of %d participants into %s", len(coded), len(pids), out)
    return results


def _clean(obj):
    """JSON-safe copy: NaN and infinities become None (strict JSON has neither)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _write_coded_csv(path: Path, coded: list[dict], label: dict) -> None:
    cols = ["participant", "participant_id", "position", "stimulus_id", "tuple_id", "type", "size", "response",
            "normalised", "plays", "elapsed_ms", "any", "any_listed", "expected", "expected_listed"]
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for c in coded:
                row = dict(c, participant=label[c["participant_id"]])
                w.writerow([_safe(row[k]) for k in cols])


def _safe(v) -> str:
    s = "" if v is None else str(v)
    return "'" + s if s[:1] in ("=", "+", "-", "@", "\t", "\r") else s


def _plots(out: Path, res: dict, cells: dict) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs: dict[str, str] = {}
    labels = [r["participant"] for r in res["per_participant"]]
    x = np.arange(len(labels))

    def save(fig, name: str, key: str) -> None:
        fig.tight_layout()
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        figs[key] = name

    colours = {"mcgurk": "#3b6fb6", "audio": "#d98b2b", "other": "#8c8c8c"}
    for scheme, fig_no in ((ANY, "12.2"), (EXPECTED, "12.3")):
        cats = CATEGORIES[scheme]
        fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(labels) + 2), 3.6))
        wbar = 0.8 / len(cats)
        for k, cat in enumerate(cats):
            ax.bar(x + (k - (len(cats) - 1) / 2) * wbar, [r[scheme][cat] for r in res["per_participant"]], wbar,
                   label=cat.capitalize() if cat != "mcgurk" else "McGurk", color=colours[cat])
        ax.set_xticks(x, labels, rotation=90 if len(labels) > 12 else 0)
        ax.set_xlabel("participant")
        ax.set_ylabel("number of responses")
        ax.set_title(f"Fig. {fig_no}: responses per participant ({SCHEME_TITLES[scheme]})", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, f"fig{fig_no.replace('.', '_')}_participants_{scheme}.png", f"fig{fig_no}")

    types, sizes = res["types"], res["sizes"]
    if res["n_complete"] >= 1:
        m = np.array(res["cell_means"][ANY]["mcgurk"]["mean"])
        se = np.array(res["cell_means"][ANY]["mcgurk"]["se"], dtype=float)
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for i, typ in enumerate(types):
            ax.errorbar(np.arange(len(sizes)) + (i - 0.5) * 0.06, m[i], yerr=2 * np.nan_to_num(se[i]), marker="o",
                        capsize=4, label=typ)
        ax.set_xticks(np.arange(len(sizes)), sizes)
        ax.set_xlabel("video size (pixels)")
        ax.set_ylabel(f"mean McGurk responses (of {len(res['tuples'])})")
        ax.set_ylim(bottom=0)
        ax.set_title("Fig. 12.4: mean McGurk responses, Any Audio - Any McGurk (±2 s.e.)", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, "fig12_4_mean_mcgurk_any.png", "fig12.4")

        cats = CATEGORIES[EXPECTED]
        conds = [f"{t[0].upper()}{'SML'[j] if len(sizes) == 3 else str(j + 1)}" for t in types
                 for j in range(len(sizes))]
        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        xx = np.arange(len(conds))
        wbar = 0.8 / len(cats)
        for k, cat in enumerate(cats):
            mm = np.array(res["cell_means"][EXPECTED][cat]["mean"]).reshape(-1)
            ss = np.nan_to_num(np.array(res["cell_means"][EXPECTED][cat]["se"], dtype=float).reshape(-1))
            ax.bar(xx + (k - 1) * wbar, mm, wbar, yerr=[np.zeros_like(ss), ss], capsize=3, color=colours[cat],
                   label="McGurk" if cat == "mcgurk" else cat.capitalize())
        ax.set_xticks(xx, conds)
        ax.set_xlabel("condition (R/S = real/synthetic; S/M/L = small/medium/large)")
        ax.set_ylabel("mean responses")
        ax.set_title("Fig. 12.5: Expected Audio - Expected McGurk - Other (+1 s.e.)", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, "fig12_5_means_expected.png", "fig12.5")

    for typ, fig_no in (("synthetic", "12.6"), ("real", "12.7")):
        if typ not in res["per_tuple"]:
            continue
        pt = res["per_tuple"][typ]
        tids = res["tuples"]
        fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(tids) + 2), 3.8))
        xx = np.arange(len(tids))
        ax.bar(xx - 0.2, [pt[t]["mcgurk"] for t in tids], 0.4, label="McGurk", color=colours["mcgurk"])
        ax.bar(xx + 0.2, [pt[t]["audio"] for t in tids], 0.4, label="Audio", color=colours["audio"])
        ax.set_xticks(xx, tids, rotation=30, ha="right")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("proportion of responses")
        ax.set_title(f"Fig. {fig_no}: {typ} videos at {res['per_tuple_size']}, Any Audio - Any McGurk", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, f"fig{fig_no.replace('.', '_')}_tuples_{typ}.png", f"fig{fig_no}")
    return figs


def _fmt(v: float, nd: int = 2) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def _report(res: dict) -> str:
    L: list[str] = []
    types, sizes = res["types"], res["sizes"]
    L.append("# McGurk experiment results\n")
    L.append(f"Database `{res['database']}`, tuples `{res['tuples_file']}`: {res['n_participants']} participant(s) "
             f"answered, {res['n_complete']} answered all {res['n_trials_per_participant']} trials "
             f"({len(res['tuples'])} tuples x {len(types)} video types x {len(sizes)} sizes).\n")
    L.append("## Responses per participant (Figs 12.2, 12.3)\n")
    L.append("| participant | answered | Any: McGurk | Any: Audio | Expected: McGurk | Expected: Audio | "
             "Expected: Other | replays |")
    L.append("|---|---|---|---|---|---|---|---|")
    for r in res["per_participant"]:
        L.append(f"| {r['participant']} | {r['n_answered']}{'' if r['complete'] else ' (incomplete)'} | "
                 f"{r[ANY]['mcgurk']} | {r[ANY]['audio']} | {r[EXPECTED]['mcgurk']} | {r[EXPECTED]['audio']} | "
                 f"{r[EXPECTED]['other']} | {r['replays']} |")
    L.append("")
    for scheme, title, k in ((ANY, "Mean McGurk responses per cell, Any Audio - Any McGurk (Fig. 12.4)", 2),
                             (EXPECTED, "Mean responses per cell, Expected Audio - Expected McGurk - Other "
                                        "(Fig. 12.5)", 1)):
        L.append(f"## {title}\n")
        cats = CATEGORIES[scheme]
        L.append("| type | size | " + " | ".join(f"{c} mean (±{k} s.e.)" for c in cats) + " |")
        L.append("|---|---|" + "---|" * len(cats))
        for i, t in enumerate(types):
            for j, s in enumerate(sizes):
                cells = []
                for c in cats:
                    m = res["cell_means"][scheme][c]["mean"][i][j]
                    se = res["cell_means"][scheme][c]["se"][i][j]
                    cells.append(f"{_fmt(m)} (±{_fmt(k * se if se is not None else float('nan'))})")
                L.append(f"| {t} | {s} | " + " | ".join(cells) + " |")
        L.append("")
    L.append("## Two-way repeated-measures ANOVA of McGurk counts (type x size)\n")
    if res["anova_note"]:
        L.append(f"Not computed: {res['anova_note']}.\n")
    else:
        for scheme in (ANY, EXPECTED):
            L.append(f"**{SCHEME_TITLES[scheme]}**\n")
            L.append("| effect | SS | df | MS | error SS | error df | F | p | partial eta² | GG epsilon | p (GG) |")
            L.append("|---|---|---|---|---|---|---|---|---|---|---|")
            for name, e in res["anova"][scheme].items():
                L.append(f"| {name} | {_fmt(e['ss'], 3)} | {e['df']:g} | {_fmt(e['ms'], 3)} | {_fmt(e['ss_error'], 3)} "
                         f"| {e['df_error']:g} | {_fmt(e['F'])} | {_fmt(e['p'], 4)} | {_fmt(e['partial_eta_sq'])} | "
                         f"{_fmt(e['gg_epsilon'], 3)} | {_fmt(e['p_gg'], 4)} |")
            L.append("")
            L.append("; ".join(f"{name}: {e['text']}" for name, e in res["anova"][scheme].items()) + "\n")
    L.append(f"## Per tuple at {res['per_tuple_size']} (Figs 12.6, 12.7; Any Audio - Any McGurk, proportions)\n")
    L.append("| tuple | " + " | ".join(f"{t} McGurk | {t} Audio" for t in types) + " |")
    L.append("|---|" + "---|---|" * len(types))
    for tid in res["tuples"]:
        L.append(f"| {tid} | " + " | ".join(f"{_fmt(res['per_tuple'][t][tid]['mcgurk'])} | "
                                             f"{_fmt(res['per_tuple'][t][tid]['audio'])}" for t in types) + " |")
    L.append("")
    L.append("## End questions\n")
    for k, q in res["questions"].items():
        L.append(f"- {q['question']} yes {q['yes']}, no {q['no']}")
    L.append(f"- Participants who replayed at least one clip (from the replay counts): {res['replay_users']}")
    if res["question_comments"]:
        L.append("\nComments:\n")
        for c in res["question_comments"]:
            text = c["comment"].replace("\n", " ").replace("|", "/")
            L.append(f"- {c['participant']} ({c['question']}): {text}")
    L.append("")
    L.append("## Responses not in any list\n")
    L.append("Coded McGurk under *Any* (everything not accepted as audio) or Other under *Expected* without being "
             "listed; review them and extend the tuple file if needed.\n")
    for scheme in (ANY, EXPECTED):
        items = res["unlisted"][scheme]
        txt = ", ".join(f"{u['tuple_id']}: {u['response']!r} x{u['count']}" for u in items) or "none"
        L.append(f"- {SCHEME_TITLES[scheme]}: {txt}")
    L.append("")
    if res.get("figures"):
        L.append("## Figures\n")
        for key, name in res["figures"].items():
            L.append(f"![Fig. {key[3:]}]({name})")
        L.append("")
    return "\n".join(L) + "\n"
