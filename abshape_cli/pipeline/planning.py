"""Planning a training request against the run store, with nothing written: each seed's whole chain of
stage keys (:func:`chain`), what is left of it (a :class:`~abshape_cli.pipeline.records.SeedRun`), and
the checks that refuse a stage before it would fail."""

from __future__ import annotations

import dataclasses

from abshape_cli.abstraction.vae import pick_device
from abshape_cli.config import AnyPreset, override
from abshape_cli.errors import AbshapeError
from abshape_cli.methods import STAGES, fixed_sections, method, resolve, train_config
from abshape_cli.pipeline.loaders import load, with_rollouts
from abshape_cli.pipeline.records import SeedRun, StageKey, Upstream, flat_potential
from registry import RunStore

INPUTS = {"vae": "a finished `abshape train-vae`"}
"""Stored stages a method needs the user to name (:attr:`~abshape_cli.methods.Recipe.inputs`), with what they are."""


def resolve_device(preset: AnyPreset) -> AnyPreset:
    """``device=auto`` → the device this machine has, before it becomes part of a stage's identity."""
    if hasattr(preset, "device"):
        device = pick_device(preset.device)
        if device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise AbshapeError(f"--device {preset.device}: this machine has no CUDA GPU that torch can use; give "
                                   "--device cpu (or auto: a GPU where there is one)")
            if device != "cuda" and int(device[5:]) >= torch.cuda.device_count():
                raise AbshapeError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA GPUs "
                                   f"(cuda:0 … cuda:{torch.cuda.device_count() - 1})")
        return override(preset, device=device)
    return preset


def stage_key(name: str, preset: AnyPreset, seed: int, parents: tuple[str, ...] = ()) -> StageKey:
    """The key of upstream stage ``name`` (:data:`~abshape_cli.methods.STAGES`) for ``seed``; a stage shared
    by the seeds (amdp, solve) records none."""
    stage = STAGES[name]
    config = stage.config(preset, seed)
    return StageKey(name, stage.kind, config, parents, config.get("seed"))


def chain(method_name: str, preset: AnyPreset, seed: int, inputs: tuple[str, ...] = (),
          after: str | None = None) -> list[StageKey]:
    """The stages one seed's training consists of, upstream first; ``inputs`` are the full ids of the
    stored stages its first stage reads. ``after`` (a stage kind) starts the chain after the method's
    upstream stage of that kind: the user gave that stage, and ``inputs`` holds its id."""
    names = list(method(method_name).recipe(preset.env).upstream(preset))
    if after is not None:
        names = names[[STAGES[n].kind for n in names].index(after) + 1:]
    keys, parents = [], inputs
    for name in names:
        keys.append(stage_key(name, preset, seed, parents))
        parents = (keys[-1].id,)
    return [*keys, StageKey("train", "train", train_config(method_name, preset, seed), parents, seed)]


def check_stage(run: SeedRun, key: StageKey, upstream: Upstream) -> None:
    """Refuse a stage that would fail on ``upstream``, or a training its shaping could not help."""
    if key.name != "train":
        check = STAGES[key.name].check
        if check is not None:
            resolve(check)(run.preset, upstream)
        return
    recipe = method(run.method).recipe(run.preset.env)
    recipe.check(run.preset)
    if recipe.check_upstream is not None:
        resolve(recipe.check_upstream)(run.preset, upstream)
    if flat_potential(upstream) and flat_refused(run):
        solved = upstream.need("abstraction").stage_id
        raise AbshapeError(f"the solved AMDP {solved} has the same value in every abstract state, so shaping with "
                           "it changes nothing; explore longer or check the goal (or pass --allow-flat-potential)")


def flat_refused(run: SeedRun) -> bool:
    """Whether a flat potential is refused for ``run``: unless --allow-flat-potential, or the AMDP is
    goal-free. A goal-free AMDP is flat (V = 0 everywhere) where no exploration episode ended, as a short
    exploration of a task whose end is hard to reach (Mountain Car's goal) leaves it; the shaping then pays
    nothing and the run is the unshaped learner's, which the automatic rules accept rather than refuse (the
    solve's summary says ``flat`` and warns)."""
    return not (run.allow_flat_potential or getattr(getattr(run.preset, "amdp", None), "goal_free", False))


def check_reused_potential(store: RunStore, run: SeedRun) -> None:
    """A finished training shaped by a flat solve is refused as a new one is (unless --allow-flat-potential):
    its solve's summary says whether it is flat; a store from before it said so has its values loaded."""
    flat: bool | None
    if run.upstream.abstraction is not None:  # train --solve ID: the given solve, loaded already
        solved, flat = run.upstream.abstraction.stage_id, flat_potential(run.upstream)
    else:
        keys = [key for key in run.keys if key.kind == "solve"]
        if not keys:
            return
        found = store.find_done(keys[0].kind, keys[0].config, keys[0].parents)
        if found is None:
            return
        solved, flat = found, (store.get(found).get("summary") or {}).get("flat")
        if flat is None:
            flat = flat_potential(load(store, found, "solve")[1])
    if flat:
        raise AbshapeError(f"the solved AMDP {solved} has the same value in every abstract state, so shaping with "
                           "it changes nothing; explore longer or check the goal (or pass --allow-flat-potential)")


def remaining(store: RunStore, run: SeedRun, force: bool = False) -> SeedRun:
    """``run`` (its whole chain, from the stored inputs) less the stages already in the store: its keys from
    the first one still to compute, its upstream loaded from the deepest finished one. A finished training
    leaves no keys (its files verified: it is reused without being read)."""
    done = [store.find_done(k.kind, k.config, k.parents) is not None for k in run.keys]
    if done[-1] and not force:
        store.verify(run.keys[-1].id)
        return dataclasses.replace(run, keys=())
    last_done = max((i for i, d in enumerate(done[:-1]) if d), default=-1)
    upstream = run.upstream
    if last_done >= 0:
        _, upstream = load(store, run.keys[last_done].id, run.keys[last_done].kind, upstream)
    keys = run.keys[last_done + 1:]
    return dataclasses.replace(run, keys=keys, upstream=with_rollouts(store, list(keys), upstream))


@dataclasses.dataclass
class Training:
    """One training request (a method, its configuration, its seeds), checked and planned against the
    store with nothing written: each seed's whole chain (``chains``, from the stored inputs) and what is
    left of it (``plans``)."""

    method: str
    preset: AnyPreset
    seeds: list[int]
    chains: dict[int, SeedRun]
    plans: dict[int, SeedRun]
    force: bool = False

    @property
    def to_run(self) -> dict[int, SeedRun]:
        return {seed: run for seed, run in self.plans.items() if run.keys}

    def replan(self, store: RunStore, seed: int) -> SeedRun:
        """``seed``'s plan now: after stages another task of the session wrote, less of the chain is left."""
        return remaining(store, self.chains[seed], self.force)

    def records(self, store: RunStore, ran: set[int]) -> list[dict]:
        return [{**store.get(self.chains[seed].keys[-1].id), "reused": seed not in ran} for seed in self.seeds]


def plan_training(store: RunStore, method_name: str, preset: AnyPreset, seeds: list[int], *,
                  inputs: dict[str, str | None] | None = None, after: tuple[str, str] | None = None,
                  force: bool = False, allow_flat_potential: bool = False, tag: str = "") -> Training:
    """Check a training request and plan it: loads the inputs (``{"vae": id}``) and, with ``after`` =
    ``(kind, id)``, the stored stage every chain starts after; then each seed's deepest finished stage;
    and checks every stage left that can be checked now. May raise; writes nothing."""
    recipe = method(method_name).recipe(preset.env)
    preset = resolve_device(preset)
    given = inputs or {}
    upstream, input_ids = Upstream(), []
    for name in recipe.inputs:
        given_id = given.get(name)
        if given_id is None:
            raise AbshapeError(f"--method {method_name} needs --{name} ID ({INPUTS[name]})")
        stage_id, upstream = load(store, given_id, name, upstream)
        input_ids.append(stage_id)
    if after is not None:
        fixed_sections(method_name, preset, after[0])  # the method reads such a stage at all
        stage_id, upstream = load(store, after[1], after[0], upstream)
        input_ids.append(stage_id)
    chains = {seed: SeedRun(method_name, preset, seed,
                            tuple(chain(method_name, preset, seed, tuple(input_ids), after[0] if after else None)),
                            upstream, allow_flat_potential, tag) for seed in seeds}
    plans = {seed: remaining(store, run, force) for seed, run in chains.items()}
    if not allow_flat_potential:  # a finished training is reused only where a new one would be allowed
        for seed, run in plans.items():
            if not run.keys and flat_refused(chains[seed]):
                check_reused_potential(store, chains[seed])
    for run in plans.values():  # what can be checked before anything runs (again as each stage starts)
        for key in run.keys:
            check_stage(run, key, run.upstream)
    return Training(method_name, preset, list(seeds), chains, plans, force)
