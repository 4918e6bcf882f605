"""``hierface modes``: a node's first modes of variation as a colour image grid (thesis Sec. 4.8)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "modes", help="draw a node's first modes of variation (rows = modes, columns = -sd, mean, +sd)",
        description="Draw the first modes of variation of one node of a trained model, like the thesis's "
                    "Figs. 4.13-4.21: one row per mode, columns -sd, mean, +sd standard deviations.")
    p.add_argument("model", metavar="MODEL", help="model directory (from `hierface train`)")
    p.add_argument("--node", metavar="NAME", help="node name (see `hierface train` summary)")
    p.add_argument("--describe", action="store_true",
                   help="print which mode does what (eye opening, brow raising, smile, mouth opening), found "
                        "from landmark geometry on the training corpus, instead of drawing")
    p.add_argument("--modes", type=int, default=4, metavar="N", help="number of modes (default 4)")
    p.add_argument("--sd", type=float, default=2.0, metavar="K", help="standard deviations either side (default 2)")
    p.add_argument("--kind", choices=["appearance", "shape", "texture"], default="appearance",
                   help="which model's modes: appearance (shape + luminance, default), shape, or texture")
    p.add_argument("--colour", choices=["auto", "pca", "lut", "grey"], default="auto",
                   help="hue/saturation: pca = vary the hue/saturation PCA weights by the same s.d. (thesis 4.8), "
                        "lut = nearest training colours from the look-up table, grey = luminance only; "
                        "auto (default) = lut for child nodes, pca for the root")
    p.add_argument("--scale", type=int, default=3, metavar="N", help="upscaling of the image (default 3)")
    p.add_argument("--out", metavar="PNG", help="output image (required unless --describe)")
    p.set_defaults(func=_modes)


def _modes(args: argparse.Namespace) -> int:
    from hierface.errors import SpecError
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.modes import mode_grid, write_mode_grid

    model = HierarchicalModel.load(args.model)
    if args.describe:
        from hierface.hierarchy.semantics import describe_modes, ensure_semantics

        ensure_semantics(model)
        print(describe_modes(model))
        return 0
    if not args.node or not args.out:
        raise SpecError("give --node NAME and --out PNG to draw modes (or --describe)")
    from hierface.io.files import check_output_file

    check_output_file(args.out)
    if args.node not in model.node_names:
        raise SpecError(f"{args.model}: no node {args.node!r}; nodes are {', '.join(model.node_names)}")
    if args.modes < 1 or args.sd <= 0 or args.scale < 1:
        raise SpecError("--modes and --scale must be >= 1 and --sd > 0")
    try:
        img = mode_grid(model, args.node, kind=args.kind, n_modes=args.modes, sd=args.sd, colour=args.colour,
                        scale=args.scale)
    except ValueError as exc:
        raise SpecError(str(exc)) from None
    write_mode_grid(args.out, img)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}): node {args.node}, {args.kind} modes")
    return 0
