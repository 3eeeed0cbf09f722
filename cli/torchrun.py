"""`msapr torchrun`: `msapr train` on several processes under torchrun's launcher, stop
signals passed on to every rank so that a stopped job exits 0."""

from __future__ import annotations

import typer
from msapr.config.errors import MsaprError

# torchrun's options are its own: they pass through unparsed, up to the word `train`.
CONTEXT = {"allow_extra_args": True, "ignore_unknown_options": True}


def command(ctx: typer.Context) -> None:
    """Run `msapr train` on several processes: torchrun's options, then `train` and its
    options.

        msapr torchrun --nproc-per-node N train --data DIR --out RUN --resume auto

    The same as `torchrun ... --no-python msapr train ...`, except for SIGTERM and SIGUSR1
    (what SLURM and Kubernetes send before a kill): they go on to every rank, which finish
    the same step, write last.pt and end, and the launcher exits with their status, 0
    (torchrun's own exits 1 on SIGTERM and dies of SIGUSR1). docs/train.md "On a cluster".
    """
    from msapr.train.launch import launch

    args = list(ctx.args)
    if "train" not in args:
        raise MsaprError("msapr torchrun takes torchrun's options, then `train` and its "
                         "options: msapr torchrun --nproc-per-node 2 train --data DIR --out RUN")
    i = args.index("train")
    raise typer.Exit(launch(args[:i], args[i + 1:]))
