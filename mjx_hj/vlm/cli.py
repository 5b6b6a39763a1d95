"""``mjx-hj vlm-eval``, ``mjx-hj vlm-train-classifier`` and ``mjx-hj vlm-report``: VLMs as failure functions (issue 15).

    mjx-hj vlm-eval --dataset DIR --technique single|pairwise|window|probe --backend openai|oracle|classifier --out DIR
                    [--base-url URL --model NAME --api-key-env VAR --concurrency 4 --timeout 120 --cache DIR]
    mjx-hj vlm-eval ... --backend hf --model-dir DIR [--max-new-tokens 256 --device auto --dtype auto --cache DIR]
    mjx-hj vlm-eval ... --backend classifier --classifier DIR [--allow-trained-trajectories]
    mjx-hj vlm-train-classifier --dataset DIR --out DIR [--labels-from RUN --heldout 0.25 --seed 0]
    mjx-hj vlm-report DIR [DIR ...] [--plot PNG]
"""

from __future__ import annotations

import argparse
from typing import Any

from mjx_hj.vlm.backends import BACKENDS
from mjx_hj.vlm.parser import TECHNIQUES


def register(commands: Any, bench: Any) -> None:
    """Add ``vlm-eval``, ``vlm-train-classifier`` and ``vlm-report`` to the hub's sub-commands (no bench)."""
    e = commands.add_parser("vlm-eval", help="evaluate a VLM (or the oracle) as a failure function on a dataset")
    e.add_argument("--dataset", required=True, help="a directory built by mjx-hj dataset build (with videos)")
    # No argparse choices: a bad value must reach the hub as a ValueError naming the accepted ones.
    e.add_argument("--technique", required=True, help=f"one of {list(TECHNIQUES)}")
    e.add_argument("--backend", required=True, help=f"one of {list(BACKENDS)}")
    e.add_argument("--out", required=True, help="directory for results.json")
    e.add_argument("--base-url", help="OpenAI-compatible API root, e.g. http://127.0.0.1:8000/v1")
    e.add_argument("--model", help="model name the server serves")
    e.add_argument("--api-key-env", help="environment variable holding the API key (none: no key sent)")
    e.add_argument("--concurrency", type=int, default=4, help="queries in flight at most")
    e.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    e.add_argument("--max-tries", type=int, default=5, help="requests per query at most (backoff on 429/5xx/timeout)")
    e.add_argument("--cache", help="response cache directory (repeats cost nothing)")
    e.add_argument("--model-dir", help="hf backend: a local transformers VLM directory (never downloaded)")
    e.add_argument("--max-new-tokens", type=int, default=256, help="hf backend: tokens generated at most (greedy)")
    e.add_argument("--device", default="auto", help="hf backend: auto (cuda if torch sees one), cpu or cuda")
    e.add_argument("--dtype", default="auto", help="hf backend: auto (the checkpoint's), float32, bfloat16 or float16")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--n", type=int, help="set size (window 276, probe 250 per question, pairwise 500 split 2:1:1)")
    e.add_argument("--n-fail", type=int, default=250, help="single: failure frames")
    e.add_argument("--n-nonfail", type=int, default=250, help="single: non-failure frames")
    e.add_argument("--views", nargs=2, default=["agentview", "wristview"], help="the composite's left and right cameras")
    e.add_argument("--prompts", help="directory of edited templates (<technique>.txt) instead of the shipped ones")
    e.add_argument("--classifier", help="classifier backend: a directory made by mjx-hj vlm-train-classifier")
    e.add_argument("--allow-trained-trajectories", action="store_true",
                   help="classifier backend: also sample the trajectories it was trained on (default: only unseen ones)")
    e.add_argument("--trajectories", nargs="+", help="sample only these trajectories (directory names)")
    e.set_defaults(func=run_eval)
    c = commands.add_parser("vlm-train-classifier",
                            help="train a failure classifier on the default encoder's frozen latents of a dataset")
    c.add_argument("--dataset", required=True, help="a directory built by mjx-hj dataset build (with videos)")
    c.add_argument("--out", required=True, help="directory for classifier.json and weights.npz")
    c.add_argument("--labels-from", help="a vlm-eval single-state --out directory: train on its answers "
                                         "(an unparsed answer counts as failure) instead of the dataset's labels")
    c.add_argument("--heldout", type=float, default=0.25, help="fraction of trajectories held out (never trained on)")
    c.add_argument("--seed", type=int, default=0, help="the split's and the initialisation's seed")
    c.add_argument("--hidden", type=int, default=64, help="hidden units of the MLP")
    c.add_argument("--steps", type=int, default=500, help="full-batch Adam-W steps")
    c.add_argument("--lr", type=float, default=3e-3)
    c.add_argument("--views", nargs=2, default=["agentview", "wristview"], help="the cameras encoded")
    c.set_defaults(func=run_train_classifier)
    r = commands.add_parser("vlm-report", help="the paper's VLM table with our runs beside it")
    r.add_argument("dirs", nargs="+", help="vlm-eval --out directories")
    r.add_argument("--plot", metavar="PNG", help="also draw the single-state and window confusion matrices there")
    r.set_defaults(func=run_report)


def run_eval(args: argparse.Namespace) -> int:
    from mjx_hj.outputs import check_output_dir
    from mjx_hj.vlm import harness
    from mjx_hj.vlm.backends import check_backend, make_judge
    from mjx_hj.vlm.parser import check_technique

    check_technique(args.technique)
    check_backend(args.backend)
    out = check_output_dir(args.out)
    if args.backend == "oracle":
        options = {}
    elif args.backend == "classifier":
        from mjx_hj.vlm.classifier import TECHNIQUES as CLASSIFIER_TECHNIQUES

        if args.technique not in CLASSIFIER_TECHNIQUES:
            raise ValueError(f"--technique {args.technique!r} is not applicable to the classifier (a failure "
                             f"function); accepted: {list(CLASSIFIER_TECHNIQUES)}")
        options = {"directory": args.classifier, "allow_trained": args.allow_trained_trajectories}
    elif args.backend == "hf":
        options = {"model_dir": args.model_dir, "max_new_tokens": args.max_new_tokens, "device": args.device,
                   "dtype": args.dtype, "cache_dir": args.cache}
    else:
        options = {"base_url": args.base_url, "model": args.model, "api_key_env": args.api_key_env,
                   "timeout": args.timeout, "max_tries": args.max_tries, "cache_dir": args.cache}
    judge = make_judge(args.backend, **options)
    res = harness.run_eval(args.dataset, args.technique, judge, out, seed=args.seed, n=args.n, n_fail=args.n_fail,
                           n_nonfail=args.n_nonfail, concurrency=args.concurrency, views=tuple(args.views),
                           prompt_dir=args.prompts, trajectories=args.trajectories)
    m = res["metrics"]
    print(f"{res['judge']} {args.technique}: acc {'-' if m['acc'] is None else format(m['acc'], '.3f')} on {m['n']} items, parse failures "
          f"{m['parse_failures']}, retries {m['retries']}, request errors {m['request_errors']} -> {out / 'results.json'}")
    return 0


def run_train_classifier(args: argparse.Namespace) -> int:
    from mjx_hj.outputs import check_output_dir
    from mjx_hj.vlm import classifier

    out = check_output_dir(args.out)
    clf = classifier.train(args.dataset, labels_from=args.labels_from, heldout=args.heldout, seed=args.seed,
                           hidden=args.hidden, steps=args.steps, lr=args.lr, views=tuple(args.views))
    clf.save(out)
    d, t = clf.spec["dataset"], clf.spec["training"]
    print(f"classifier on {clf.spec['encoder_id']}: {t['frames']} frames ({t['failure_frames']} failure) of "
          f"{len(d['train_trajectories'])} trajectories; held out {len(d['heldout_trajectories'])}; train acc "
          f"fail {t['train_acc_fail']:.3f} / non-fail {t['train_acc_nonfail']:.3f}; labels "
          f"{'dataset' if clf.spec['labels'] == 'dataset' else clf.spec['labels']} -> {out}")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from mjx_hj.vlm.report import confusion_plot, table

    print(table(args.dirs))
    if args.plot:
        print(f"confusion matrices written to {confusion_plot(args.dirs, args.plot)}")
    return 0
