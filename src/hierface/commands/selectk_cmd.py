"""``hierface select-k``: the search for the number of clusters / states (thesis 5.2.2, 7.4)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "select-k", help="search the number of GMM clusters (or HMM states) and the appearance energy",
        description="Reproduce the search of Sec. 5.2.2: for each appearance energy and each k, several "
                    "trials of the GMM (or HMM, 7.4) on the speech node's 50 Hz appearance vectors; the lowest "
                    "negative log-likelihood per cell, the plateau, a table (JSON, Markdown) and a plot.")
    p.add_argument("model", metavar="MODEL", help="trained model directory (its speech node's parameters are used)")
    p.add_argument("--ks", default="10,20,40,60,80,100,120,140", help="k values (default 10..140)")
    p.add_argument("--energies", default="0.95,0.85,0.75,0.65,0.55", help="appearance energies")
    p.add_argument("--trials", type=int, default=5, help="fits per cell (thesis: 20; default 5)")
    p.add_argument("--kind", choices=["gmm", "hmm"], default="gmm")
    p.add_argument("--budget", type=float, default=600, metavar="S", help="time budget in seconds (default 600)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import check_output_dir, write_json
    from hierface.synthesis.selectk import plot_select_k, select_k
    from hierface.synthesis.pipeline import fill_gaps, to_param_rate
    from hierface.synthesis.stage import model_corpus, node_observations, speech_node

    out = check_output_dir(args.out)
    model = HierarchicalModel.load(args.model)
    node = speech_node(model)
    obs = node_observations(model, model_corpus(model), node)
    tracks = []
    for o in obs:
        filled, missing = fill_gaps(o.appearance)
        if missing <= 0.2:
            tracks.append(to_param_rate(filled, fps=o.fps))
    ks = [int(k) for k in args.ks.split(",")]
    energies = [float(e) for e in args.energies.split(",")]
    table = select_k(tracks, ks=ks, energies=energies, trials=args.trials, time_budget_s=args.budget,
                     model=args.kind, random_state=args.seed)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "select_k.json", {"node": node, "kind": args.kind, "table": table})
    plot_select_k(table, out / "select_k.png")
    lines = ["| energy | dims | k | trials | NLL per frame | plateau k |", "|---|---|---|---|---|---|"]
    for row in table:
        lines.append(f"| {row['energy']:.2f} | {row['n_dims']} | {row['k']} | {row['trials_done']} | "
                     f"{row['nll_per_frame']:.4g} | {row.get('plateau_k', '')} |")
    (out / "select_k.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    print(f"wrote {out / 'select_k.json'}, {out / 'select_k.png'}")
    return 0
