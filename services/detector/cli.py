"""``poker-detector``: the detector service, and its data, training and evaluation commands.

    poker-detector [serve] [--config FILE]            run the service
    poker-detector synth [--decks DIR ...] --out DIR --count N --seed S  write a synthetic YOLO-format dataset
    poker-detector enrol --photos DIR --out DECK_DIR   a deck folder from photos of a user's 52 cards
    poker-detector train [--data DIR]... [--out DIR]   train (and export) the project's detector
    poker-detector train --resume RUN/last.pt         go on with a stopped training run
    poker-detector train --from M --decks DECK_DIR --minutes N  fine-tune on a user's deck within N minutes
    poker-detector eval [--data DIR] [--model M] [--boxes B]  mAP on a YOLO-format dataset (per deck where it has decks.txt)
    poker-detector export CHECKPOINT [--out M] [--hw H W]  export a training checkpoint to ONNX
    poker-detector corners synth --decks DIR ... --out DIR --photos N [--faces N] [--view V] --seed S  crops (twin rack photos, or faces)
    poker-detector corners synth --view box --decks DIR ... --out DIR --scenes N --seed S  index-box crops of scenes (the second stage)
    poker-detector corners synth --fonts N --out DIR --seed S                  corner crops typeset with the machine's fonts
    poker-detector corners train --data DIR ... [--val DIR ...] [--out DIR]   train the corner classifier (of the crops' view)
    poker-detector corners combine --classifiers A.onnx B.onnx --out X.onnx [--alone P]   one classifier of all their nets (probabilities multiplied)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services.core.cli import service_or_command
from services.core.errors import PokerError

from .corners import VIEWS
from .inference import SHIPPED_DECKS_RACK_MODEL, SHIPPED_MODEL as DEFAULT_MODEL

PRECISION_HELP = "the forward pass in bf16 or fp32 (auto, the default: bf16 where the CPU computes it natively)"


def deck_list(decks: list[str] | None, styles: str | None) -> tuple:
    """Decks from ``--decks`` folders or names and ``--styles`` drawn styles (default: the drawn
    training styles)."""
    from services.core.cardface import STYLE_NAMES, STYLES
    from services.core.decks import resolve_deck

    names = list(decks or []) + (styles.split(",") if styles else [])
    if styles:
        unknown = set(styles.split(",")) - set(STYLES)
        if unknown:
            raise PokerError(f"unknown card style {sorted(unknown)[0]!r} (known: {', '.join(STYLES)})")
    return tuple(resolve_deck(name) for name in (names or STYLE_NAMES))


def _synth(args) -> int:
    from .synthetic import write_yolo_dataset

    decks = deck_list(args.decks, args.styles)
    if args.twin:
        from sim.photos import write_twin_dataset

        yaml = write_twin_dataset(Path(args.out), args.count, args.seed, decks)
    else:
        yaml = write_yolo_dataset(Path(args.out), args.count, args.seed, decks)
    print(f"wrote {args.count} scenes of {', '.join(d.name for d in decks)}: {yaml} "
          f"(samples: {Path(args.out) / 'samples.jpg'})")
    return 0


def _enrol(args) -> int:
    from .enrol import enrol_photos

    out = enrol_photos(Path(args.photos), Path(args.out))
    print(f"enrolled 52 cards into {out} (check {out / 'contact-sheet.png'})")
    return 0


def _train(args) -> int:
    from .train import TrainSettings, resume_settings, train

    if args.resume:
        return _report(train(resume_settings(args.resume)))
    if args.frozen and args.deck:
        raise PokerError("train --frozen goes with --from and --data: the fine-tune on a deck leaves its own parts "
                         "as they are")
    if args.deck:
        return _finetune(args)
    if args.replay:
        raise PokerError("train --replay goes with --decks DECK_DIR (the fine-tune on a deck)")
    data = args.data or []
    synthetic = args.synthetic
    if not data:  # the synthetic recipe of the shipped model
        root = Path(args.workdir)
        from .synthetic import write_yolo_dataset

        for name, count, seed in (("synth-train", args.count, args.seed), ("synth-val", 400, args.seed + 1)):
            if not (root / name / "data.yaml").exists():
                write_yolo_dataset(root / name, count, seed)
        data, val = [str(root / "synth-train")], args.val or str(root / "synth-val")
    else:
        val = args.val
    if args.synthetic_ratio > 0 and not synthetic:
        from .synthetic import write_yolo_dataset

        synthetic = str(Path(args.workdir) / "synth-mix")
        if not (Path(synthetic) / "data.yaml").exists():
            write_yolo_dataset(Path(synthetic), max(200, args.count // 10), args.seed + 2)
    settings = TrainSettings(train=data, val=val, out=args.out, epochs=args.epochs, batch=args.batch, lr=args.lr,
                             seed=args.seed, width=args.width, threads=args.threads, steps_per_epoch=args.steps,
                             init=args.init, synthetic=synthetic, synthetic_ratio=args.synthetic_ratio,
                             minutes=args.minutes or 0.0, precision=args.precision, frozen=tuple(args.frozen or ()),
                             extra={"command": " ".join(sys.argv)})
    return _report(train(settings))


def _finetune(args) -> int:
    from .finetune import finetune_on_deck, report_lines

    if not args.init or not args.minutes:
        raise PokerError("train --decks needs --from MODEL and --minutes M")
    r = finetune_on_deck(args.init, args.deck, args.minutes, args.out, args.seed, replay=tuple(args.replay or ()))
    print(f"fine-tuned on {r['deck']} in {r['wall_s'] / 60:.1f} min ({r['steps']} steps): {r['onnx']}, {r['rack_onnx']}")
    print("  (mAP on fresh scenes; the corner classifier's accuracy on fresh rack photos)")
    print("\n".join(report_lines(r)))
    print(f"  corner classifier: {r['corners_onnx']}; box classifier: {r['boxes_onnx']}")
    return 0


def _report(result: dict) -> int:
    print(json.dumps({"onnx": result["onnx"], "train_wall_s": result["train_wall_s"],
                      "final": result["history"][-1]}))
    return 0


def _export(args) -> int:
    from .train import export_checkpoint

    print(f"wrote {export_checkpoint(args.checkpoint, args.out, tuple(args.hw))}")
    return 0


def _corners(args) -> int:
    if args.action == "synth":
        from .cornerdata import write_box_crops, write_corner_crops, write_face_crops

        view = VIEWS[args.view]
        if args.fonts:
            from .fontcorners import write_font_crops

            out = write_font_crops(args.out, args.fonts, args.seed, view=view)
            print(f"wrote {args.fonts} corner crops typeset with this machine's fonts to {out} "
                  f"(samples: {out / 'samples.png'})")
            return 0
        decks = deck_list(args.decks, args.styles)
        if view.name == "box":
            if args.faces:
                raise PokerError("corners synth --view box crops the index boxes of scenes: give --scenes N, not --faces")
            out = write_box_crops(args.out, args.scenes, args.seed, decks)
            print(f"wrote the box crops of {args.scenes} scenes to {out} (samples: {out / 'samples.png'})")
        elif args.faces:
            out = write_face_crops(args.out, args.faces, args.seed, decks, view=view)
            print(f"wrote {args.faces} {view.name} crops made from the faces to {out} (samples: {out / 'samples.png'})")
        else:
            out = write_corner_crops({view: args.out}, args.photos, args.seed, decks)[view]
            print(f"wrote the {view.name} crops of {args.photos} rack photos to {out} (samples: {out / 'samples.png'})")
        return 0
    from .cornertrain import CornerSettings, combine_corners, resume_corner_settings, train_corners

    if args.action == "combine":
        if not args.classifiers or len(args.classifiers) < 2 or not args.out.endswith(".onnx"):
            raise PokerError("corners combine needs --classifiers A.onnx B.onnx ... and --out X.onnx")
        out = combine_corners(args.classifiers, args.out, args.alone, args.suit)
        from .corners import CornerClassifier

        print(f"wrote {out} (nets of each view: {CornerClassifier(out).nets})")
        return 0
    if args.resume:
        settings = resume_corner_settings(args.resume)
    elif not args.data:
        raise PokerError("corners train needs --data DIR (corner crops from 'poker-detector corners synth')")
    else:
        settings = CornerSettings(train=args.data, val=args.val or [], out=args.out, epochs=args.epochs, lr=args.lr,
                                  seed=args.seed, width=args.width, init=args.init, member=args.member,
                                  minutes=args.minutes or 0.0,
                                  zoom=args.zoom, glare=args.glare, precision=args.precision,
                                  extra={"command": " ".join(sys.argv)})
    return _report(train_corners(settings))


def _eval(args) -> int:
    from .evaluation import evaluate_command

    return evaluate_command(args)


def _serve(argv) -> int:
    from .service import main as serve_main

    return serve_main(argv)


def main(argv=None) -> int:
    return service_or_command(argv, ("synth", "enrol", "train", "eval", "export", "corners"), _serve, _command, __doc__)


def _command(argv: list) -> int:
    parser = argparse.ArgumentParser(prog="poker-detector")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("synth", help="write a synthetic YOLO-format dataset")
    p.add_argument("--out", required=True)
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--decks", nargs="+", metavar="DECK", help="deck folders or shipped deck names")
    p.add_argument("--styles", help="comma-separated drawn card styles (default without --decks: the training styles)")
    p.add_argument("--twin", action="store_true", help="labelled rack photos from the twin instead of scenes")
    p = sub.add_parser("enrol", help="a deck folder from photos of your 52 cards")
    p.add_argument("--photos", required=True, help="one photo a card (AS.jpg ...), or photos with NAME.txt listing their cards")
    p.add_argument("--out", required=True, help="the new deck folder")
    p = sub.add_parser("train", help="train the project's detector and export it to ONNX")
    p.add_argument("--data", action="append", help="YOLO-format dataset (repeatable); default: synthetic")
    p.add_argument("--val", help="validation dataset")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--workdir", default="data", help="where synthetic datasets are written")
    p.add_argument("--count", type=int, default=9000, help="synthetic training scenes")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=0, help="steps per epoch (0: one pass)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", default="auto", help=PRECISION_HELP)
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (AdamW, warm-up then cosine)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=0,
                   help="channels of the detector's first level (default: the --from model's, or 64); "
                        "a narrower --from model is widened to it")
    p.add_argument("--from", dest="init", help="fine-tune from this model (.onnx with its .pt, or .pt)")
    p.add_argument("--frozen", nargs="+", metavar="PART",
                   help="with --from: parts of its detector left as they are, from the first (stem p3: a step costs "
                        "less and the model forgets less; a part it does not have is refused with the list)")
    p.add_argument("--synthetic", help="synthetic dataset to mix in")
    p.add_argument("--synthetic-ratio", type=float, default=0.0, help="share of synthetic images per batch")
    p.add_argument("--resume", metavar="LAST_PT", help="go on with a stopped run from its last.pt (its own settings)")
    p.add_argument("--decks", dest="deck", metavar="DECK_DIR", help="fine-tune --from MODEL on this deck folder, replaying the known decks")
    p.add_argument("--minutes", type=float, help="wall-time budget (with --decks: of the whole command)")
    p.add_argument("--replay", nargs="+", metavar="DECK",
                   help="with --decks: more decks to replay besides the shipped ones and the drawn styles "
                        "(folders or names: the decks the --from model was trained on, so it forgets none)")
    p = sub.add_parser("export", help="export a training checkpoint (its EMA weights) to ONNX")
    p.add_argument("checkpoint")
    p.add_argument("--out", default=DEFAULT_MODEL)
    p.add_argument("--hw", type=int, nargs=2, default=[480, 640], metavar=("H", "W"),
                   help="input size (multiples of 16); 192 640 for the rack model")
    p = sub.add_parser("eval", help="evaluate a model")
    p.add_argument("--data", help="YOLO-format dataset (default: a held-out synthetic set)")
    p.add_argument("--model", default=DEFAULT_MODEL)
    p.add_argument("--boxes", metavar="ONNX", help="read each box the model finds again with this box classifier "
                   "(the second stage; cards-boxes for the shipped one)")
    p.add_argument("--rack-photos", type=int, default=100, help="twin rack photos for the exact-13 rate")
    p.add_argument("--rack-model", default=str(SHIPPED_DECKS_RACK_MODEL), help="the model the service reads racks with")
    p.add_argument("--rack-deck", help="the deck of the twin rack photos (default: the twin's, sim.deck)")
    p.add_argument("--holdout", type=int, default=300, help="held-out synthetic scenes (without --data)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("corners", help="the corner classifier: its data and its training")
    p.add_argument("action", choices=("synth", "train", "combine"))
    p.add_argument("--classifiers", nargs="+", metavar="ONNX", help="combine: classifiers of different views")
    p.add_argument("--alone", type=float, metavar="P",
                   help="combine: how sure the combined classifier must be to read a card against the detector "
                        "(calibrated on deals held out of its training; default 0.85)")
    p.add_argument("--suit", type=float, metavar="P",
                   help="combine: how sure it must be to give the detector's rank another suit (default: no bar)")
    p.add_argument("--decks", nargs="+", metavar="DECK", help="synth: deck folders or shipped deck names")
    p.add_argument("--styles", help="synth: comma-separated drawn card styles")
    p.add_argument("--photos", type=int, default=400, help="synth: twin rack photos (13 crops each)")
    p.add_argument("--faces", type=int, default=0, help="synth: this many crops made straight from the faces instead")
    p.add_argument("--scenes", type=int, default=2000, help="synth --view box: synthetic scenes whose index boxes are cropped")
    p.add_argument("--fonts", type=int, default=0,
                   help="synth: this many crops of indices typeset with the machine's fonts instead (no --decks)")
    p.add_argument("--view", choices=tuple(VIEWS), default="index",
                   help="synth: what each crop shows: the top-left index, the card's upper half (index and pips), "
                        "or a scene's index box as the detector finds it (the second stage)")
    p.add_argument("--out", default="runs/train-corners", help="synth: the crops' folder; train: the run's folder")
    p.add_argument("--data", nargs="+", help="train: crop folders to train on")
    p.add_argument("--val", nargs="+", help="train: crop folders scored after every epoch, each on its own")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from", dest="init", help="train: fine-tune from this classifier (.onnx with its .pt, or .pt)")
    p.add_argument("--member", type=int, default=0,
                   help="train: with --from, the net of its view's ensemble to start from (0: the first)")
    p.add_argument("--resume", metavar="LAST_PT", help="train: go on with a stopped run")
    p.add_argument("--minutes", type=float, help="train: wall-time budget of the steps")
    p.add_argument("--zoom", type=float, default=1.1, help="train: scale the crops by up to this much either way")
    p.add_argument("--glare", type=float, default=0.0,
                   help="train: the share of crops given a highlight as the rack photo's, on the fly (default 0: none)")
    p.add_argument("--precision", default="auto", help=f"train: {PRECISION_HELP}")
    args = parser.parse_args(argv)
    try:
        return {"synth": _synth, "enrol": _enrol, "train": _train, "eval": _eval, "export": _export,
                "corners": _corners}[args.cmd](args)
    except (PokerError, FileNotFoundError) as exc:  # a DeckError is a PokerError
        print(f"poker-detector {args.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
