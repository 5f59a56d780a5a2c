"""``evaluate``: a trained agent's greedy episodes on a separately seeded, unshaped environment, stored as an
``evaluate`` stage beside its training, and optionally a video of them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from abshape_cli import requests
from abshape_cli.cli.help import Json, Store
from abshape_cli.cli.shell import progress_bars, user_errors
from abshape_cli.store import existing_store


def evaluate(train_id: Annotated[str, typer.Argument(help="A finished training stage (an id or a unique prefix, as `abshape runs list` shows it).")],
             episodes: Annotated[int, typer.Option("--episodes", help="Greedy episodes to play.")] = 20,
             seed: Annotated[int | None, typer.Option("--seed", help="The first episode's reset seed, the others continuing its generator (default: one drawn from the training seed, on a stream training never uses).")] = None,
             video: Annotated[Path | None, typer.Option("--video", help="Write a video of the first episodes: out.mp4 (needs pip install 'abshape\\[video]') or out.gif.")] = None,
             video_episodes: Annotated[int | None, typer.Option("--video-episodes", help="With --video: how many of the episodes it shows (default: 1).")] = None,
             store: Store = None, as_json: Json = False) -> None:
    """Play a trained agent greedily (any method: its policy and the observations it was trained on) and print
    each episode's return; the returns are stored as an evaluate stage whose parent is the training."""
    with user_errors(as_json):
        requests.check_evaluate(episodes, video, video_episodes)
        run_store = existing_store(store)
        from abshape_cli.pipeline.agents import evaluate_stage

        with progress_bars(as_json) as report:
            record = evaluate_stage(run_store, train_id, episodes, seed, video=video,
                                    video_episodes=video_episodes or 1, report=report)
    if as_json:
        typer.echo(json.dumps(record, default=str, indent=2))
        return
    import numpy as np

    returns = np.asarray(record["returns"], dtype=float)
    config = record["config"]
    typer.echo(f"{config['method']} on {config['env']} (training {record['parents'][0][:8]}, seed {config['seed']}): "
               f"{len(returns)} greedy episodes from seed {config['eval_seed']}")
    typer.echo(f"return {returns.mean():.2f} ± {returns.std():.2f} (mean ± std; min {returns.min():.2f}, "
               f"max {returns.max():.2f})")
    typer.echo("returns: " + ", ".join(f"{r:g}" for r in returns))
    typer.echo(f"{'reused' if record['reused'] else 'stored'} evaluate stage {record['id'][:8]}")
    if video is not None:
        typer.echo(f"wrote {video}")
