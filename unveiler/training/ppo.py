"""PPO fine-tuning of the SRE in the selection MDP (``unveiler ppo``; the paper's Section IV-A).

Reads top to bottom like cleanrl's ``ppo.py``: start from the imitation weights; per iteration,
worker processes play episodes of :class:`~unveiler.training.selection_env.SelectionEnv` with
the current policy (each worker owns one simulator and one copy of the network), the learner
computes GAE advantages per episode, then runs a few epochs of the clipped PPO objective over
minibatches, stopping early when the approximate KL to the rollout policy passes
``target_kl`` (optionally penalising the exact KL to the initial imitation policy,
``reference_kl_coef``); then it logs the curves and writes a checkpoint.

The action space is the variable-size masked categorical over the visible objects: the SRE's
logits are -inf on padded slots, so a padded minibatch gives every real object exactly the
probability it had alone (padding changes nothing in the policy). No RL library is used:
stable-baselines3's MaskablePPO (sb3-contrib) wants a fixed Discrete(n) space with flat array
observations, and torchrl's masked categoricals need a TensorDict pipeline around the simulator;
either would need the SRE's variable-length object sets padded into fixed tensors before the
policy, which is what this module does inside the network instead.

The network stays in eval mode throughout (dropout off, batch-norm statistics frozen), so the
policy that sampled an action and the one the loss evaluates are the same function of the weights.
The value head (on the SRE's pooled object tokens) starts untrained: the first
``value_warmup_iterations`` iterations train it alone, so that the first policy updates follow
advantages from a fitted baseline.

The run folder holds ``state.pt`` (network, optimiser, iteration, curves, the next episode
index; rewritten atomically after every iteration, so a stopped run resumes), the latest weights
``sre-<config>.safetensors`` (with the transition model, iterations and environment steps in
their metadata), a snapshot every ``snapshot_every`` iterations under ``snapshots/``,
``curves.json`` / ``curves.png`` and ``ppo_config.json``.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unveiler.core.records import atomic_path, portable_path, write_text_atomic
from unveiler.core.seeding import split_seed, torch_state_kept
from unveiler.core.types import Observation, Outcome
from unveiler.core.workers import WorkerPool
from unveiler.nn.checkpoints import load_checkpoint, save_checkpoint, sha256
from unveiler.selectors.sre import KIND as SRE_KIND
from unveiler.selectors.sre import LEGACY_FIELDS, SREConfig, SRENetwork, default_weights, sre_config, sre_inputs, stack_inputs
from unveiler.training.curves import plot_curves
from unveiler.training.selection_env import TRANSITIONS, MDPConfig, RewardConfig, SelectionEnv

PLOTTED = ("return", "success", "episode_length", "entropy", "approx_kl", "clip_fraction")
"""The curves a run's curves.png shows, against environment steps."""

CURVE_KEYS = (
    "iteration",
    "env_steps",
    "episodes",
    "wall_s",
    "return",
    "success",
    "episode_length",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "policy_loss",
    "value_loss",
    "explained_variance",
    "epochs_run",
    "scene_errors",
    "reference_kl",
)


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings (the values of the shipped run are the defaults). Each field's ``help`` says
    what it is (it is also the ``unveiler ppo`` flag's text); ``mdp`` and ``reward`` are the
    selection MDP's episodes and the constants of Eq. 2."""

    iterations: int = field(default=60, metadata={"help": "rollout-and-update rounds"})
    episodes_per_iteration: int = field(default=48, metadata={"help": "episodes played per round (split over the workers)", "flag": "--episodes"})
    epochs: int = field(default=4, metadata={"help": "passes over a round's steps"})
    minibatch_size: int = field(default=32, metadata={"help": "steps per gradient step"})
    lr: float = field(default=1e-5, metadata={"help": "Adam learning rate of the network (fine-tuning: small)"})
    value_lr: float = field(default=3e-4, metadata={"help": "the value head's learning rate (it starts untrained)"})
    max_grad_norm: float = field(default=0.5, metadata={"help": "gradient clipping norm"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE's lambda (gamma is the MDP's)"})
    clip: float = field(default=0.2, metadata={"help": "the ratio clip epsilon"})
    value_coef: float = field(default=0.5, metadata={"help": "weight of the value loss"})
    entropy_coef: float = field(default=0.01, metadata={"help": "weight of the entropy bonus"})
    target_kl: float = field(default=0.03, metadata={"help": "stop a round's epochs once the approximate KL passes this"})
    reference_kl_coef: float = field(
        default=0.0,
        metadata={
            "help": "weight of a penalty KL(pi || pi_init), the exact KL between the current and the initial (imitation) policy on each "
            "visited state, which keeps noisy advantages from dragging the policy away from the imitation solution (0: plain PPO; "
            "the KL is logged either way as reference_kl)"
        },
    )
    value_warmup_iterations: int = field(default=2, metadata={"help": "first rounds in which only the value head learns"})
    transition: str = field(
        default="ideal", metadata={"help": "ideal: the oracle's removal check; physical: the executor's push-grasp", "choices": TRANSITIONS}
    )
    executor: str = field(default="fcn", metadata={"help": "the physical model's executor"})
    workers: int = field(default=2, metadata={"help": "rollout processes"})
    threads: int = field(default=2, metadata={"help": "the learner's torch threads"})
    first_episode: int = field(
        default=3_000_000,
        metadata={"help": "index of the first training-split episode seed (episodes are numbered on from it across rounds, so no scene repeats)"},
    )
    snapshot_every: int = field(default=10, metadata={"help": "keep the weights of every this many rounds"})
    seed: int = field(default=0, metadata={"help": "seeds the minibatch order and torch"})
    mdp: MDPConfig = field(default_factory=MDPConfig, metadata={"help": "the selection MDP's episodes"})
    reward: RewardConfig = field(default_factory=RewardConfig, metadata={"help": "the constants of Eq. 2"})

    def __post_init__(self) -> None:
        if self.transition not in TRANSITIONS:
            raise ValueError(f"PPOConfig.transition must be one of {TRANSITIONS}, got {self.transition!r}")
        for name in ("iterations", "episodes_per_iteration", "epochs", "minibatch_size", "workers", "threads", "snapshot_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.reference_kl_coef < 0:
            raise ValueError(f"PPOConfig.reference_kl_coef must be non-negative, got {self.reference_kl_coef}")
        if not 0 < self.clip < 1 or not 0 <= self.gae_lambda <= 1 or self.lr <= 0 or self.value_lr <= 0:
            raise ValueError(
                f"PPOConfig: clip must be in (0, 1), gae_lambda in [0, 1], lr and value_lr > 0 (got {self.clip}, {self.gae_lambda}, {self.lr}, {self.value_lr})"
            )


# -- the math (analytic tests in tests/training/test_ppo.py) --------------------------------------


def gae(rewards: np.ndarray, values: np.ndarray, bootstrap: float, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over one episode.

    Args:
        rewards, values: (T,) r_t and V(s_t).
        bootstrap: V(s_T) after the last step: 0 when the episode terminated, the value of the
            last state when it was truncated.
    Returns:
        advantages (T,) with A_t = sum_k (gamma lam)^k delta_{t+k},
        delta_t = r_t + gamma V(s_{t+1}) - V(s_t); and returns (T,) = A_t + V(s_t).
    """
    rewards, values = np.asarray(rewards, dtype=np.float64), np.asarray(values, dtype=np.float64)
    if rewards.shape != values.shape or rewards.ndim != 1:
        raise ValueError(f"rewards and values must be (T,) arrays of one length, got {rewards.shape} and {values.shape}")
    next_values = np.append(values[1:], bootstrap)
    deltas = rewards + gamma * next_values - values
    advantages = np.zeros_like(deltas)
    running = 0.0
    for t in range(len(deltas) - 1, -1, -1):
        running = deltas[t] + gamma * lam * running
        advantages[t] = running
    return advantages, advantages + values


def masked_log_probs(logits: torch.Tensor) -> torch.Tensor:
    """(B, N) logits with -inf on invalid slots -> log-probabilities of the masked categorical
    (-inf on invalid slots)."""
    return torch.log_softmax(logits, dim=-1)


def masked_entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """(B, N) masked log-probabilities -> (B,) entropies (invalid slots contribute 0, not NaN)."""
    # -inf is replaced before the product: 0 * -inf would be NaN, and so would its gradient even
    # behind a torch.where.
    finite = torch.where(torch.isfinite(log_probs), log_probs, torch.zeros_like(log_probs))
    return -(log_probs.exp() * finite).sum(-1)


def masked_kl(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """(B, N) masked log-probabilities of p and q (-inf on the same invalid slots) -> (B,)
    KL(p || q) = sum_a p(a) (log p(a) - log q(a)) over the valid slots."""
    valid = torch.isfinite(log_p)
    difference = torch.where(valid, log_p - torch.where(valid, log_q, torch.zeros_like(log_q)), torch.zeros_like(log_p))
    return (log_p.exp() * difference).sum(-1)


def ppo_loss(
    new_log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    new_values: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    clip: float,
    value_coef: float,
    entropy_coef: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The clipped PPO objective (to minimise), all inputs (B,):

        L = -mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A)) + c_v mean((V - R)^2) - c_e mean(H)

    with rho = exp(new_log_prob - old_log_prob). Also returns the policy and value losses, the
    entropy, the approximate KL mean((rho - 1) - log rho) and the clip fraction."""
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    policy_loss = -torch.min(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages).mean()
    value_loss = ((new_values - returns) ** 2).mean()
    mean_entropy = entropy.mean()
    loss = policy_loss + value_coef * value_loss - entropy_coef * mean_entropy
    with torch.no_grad():
        stats = {
            "policy_loss": float(policy_loss),
            "value_loss": float(value_loss),
            "entropy": float(mean_entropy),
            "approx_kl": float(((ratio - 1) - log_ratio).mean()),
            "clip_fraction": float(((ratio - 1).abs() > clip).float().mean()),
        }
    return loss, stats


def explained_variance(predicted: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - predicted) / Var(target) (NaN when the target does not vary)."""
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - predicted)) / var


# -- rollouts --------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One played episode: per step the observation, action, its log-probability under the
    rollout policy, V(s), the reward and the outcome; ``bootstrap`` is V of the state after a
    truncation (0 after termination)."""

    seed: int
    scene: dict[str, Any]
    observations: list[Observation]
    actions: list[int]
    log_probs: list[float]
    values: list[float]
    rewards: list[float]
    outcomes: list[str]
    bootstrap: float = 0.0

    @property
    def success(self) -> bool:
        return bool(self.outcomes) and self.outcomes[-1] == Outcome.TARGET_RETRIEVED.value


def _worker_setup(sre: SREConfig, transition: str, executor: str, mdp: MDPConfig, reward: RewardConfig) -> tuple[SelectionEnv, SRENetwork]:
    """A worker's state: one simulator and one network, built once in the worker process and
    kept across rounds (:class:`~unveiler.core.workers.WorkerPool`)."""
    from unveiler.training.selection_env import make_transition

    torch.set_num_threads(1)  # the workers use every core between them
    return SelectionEnv(make_transition(transition, executor), mdp, reward), SRENetwork(sre).eval()


def _policy_step(network: SRENetwork, obs: Observation, rng: np.random.Generator) -> tuple[int, float, float]:
    scene, target, objects = sre_inputs(obs, network.config)
    with torch.inference_mode():
        logits, value = network(scene, target, objects, torch.ones(1, obs.n_objects, dtype=torch.bool))
    log_probs = masked_log_probs(logits.double())[0].numpy()
    action = int(rng.choice(obs.n_objects, p=np.exp(log_probs) / np.exp(log_probs).sum()))
    return action, float(log_probs[action]), float(value[0])


def play_episodes(state: tuple[SelectionEnv, SRENetwork], task: tuple[dict[str, torch.Tensor], Sequence[int]]) -> tuple[list[Episode], list[str]]:
    """Worker task on the worker's (env, network): play one episode per seed of ``task`` with its
    weights; returns the episodes and the errors of episodes that could not be played (a failed
    scene costs its episode only)."""
    env, network = state
    weights, seeds = task
    network.load_state_dict(weights)
    episodes, errors = [], []
    for seed in seeds:
        try:
            episodes.append(_play(env, network, seed))
        except Exception as exc:  # noqa: BLE001 - one bad scene must not stop training
            errors.append(f"seed {seed}: {type(exc).__name__}: {exc}")
    return episodes, errors


def _play(env, network: SRENetwork, seed: int) -> Episode:
    rng = np.random.default_rng([seed, 7])
    _, info = env.reset(seed=seed)
    episode = Episode(seed, info["scene"], [], [], [], [], [], [])
    while True:
        obs = info["observation"]
        action, log_prob, value = _policy_step(network, obs, rng)
        _, reward, terminated, truncated, info = env.step(action)
        episode.observations.append(obs)
        episode.actions.append(action)
        episode.log_probs.append(log_prob)
        episode.values.append(value)
        episode.rewards.append(reward)
        episode.outcomes.append(info["outcome"].value)
        if terminated:
            return episode
        if truncated:
            episode.bootstrap = _policy_step(network, info["observation"], rng)[2]
            return episode


def greedy_returns(selector, env, seeds: Sequence[int]) -> dict[str, Any]:
    """A selector acting greedily (its ``Selection.index``) in a SelectionEnv, one episode per
    seed: how a policy does in the MDP itself, e.g. before and after fine-tuning under the same
    transition model. Returns per-episode returns, successes, lengths and the failed attempts
    (``NO_VALID_ACTION`` steps), with their means."""
    returns, successes, lengths, failed, first_target_failed = [], [], [], 0, 0
    for seed in seeds:
        _, info = env.reset(seed=seed)
        total, steps = 0.0, 0
        while True:
            _, reward, terminated, truncated, info = env.step(selector.select(info["observation"]).index)
            total, steps = total + reward, steps + 1
            failed += info["outcome"] is Outcome.NO_VALID_ACTION
            first_target_failed += steps == 1 and info["reward_terms"]["access"] < 0
            if terminated or truncated:
                break
        returns.append(total)
        successes.append(info["outcome"] is Outcome.TARGET_RETRIEVED)
        lengths.append(steps)
    return {
        "episodes": len(returns),
        "mean_return": float(np.mean(returns)),
        "success": float(np.mean(successes)),
        "mean_length": float(np.mean(lengths)),
        "failed_attempts": int(failed),
        "premature_first_target": int(first_target_failed),
        "returns": returns,
        "lengths": lengths,
    }


def mdp_eval(
    weights: Sequence[str],
    transition: str,
    mdp: MDPConfig,
    seeds: Sequence[int],
    executor: str = "fcn",
    threads: int = 1,
    out: str | os.PathLike[str] | None = None,
    command: str | None = None,
    report: Callable[[str], Any] = print,
) -> dict[str, Any]:
    """:func:`greedy_returns` of each SRE checkpoint in ``weights`` (a bare name is a shipped
    file) in one SelectionEnv (``transition`` model, ``mdp`` episodes, one per seed), to compare
    weights under one transition model. Passes one line per checkpoint to ``report``; returns
    (and writes as JSON to ``out`` when given, with ``command``) the transition, the MDP and one
    row per checkpoint."""
    from unveiler.core.registry import make_selector
    from unveiler.training.selection_env import SelectionEnv, make_transition

    env = SelectionEnv(make_transition(transition, executor), mdp)
    try:
        rows = {}
        for name in weights:
            with torch_state_kept(threads):  # the selector and the transition's decoder run on ``threads`` torch threads
                result = greedy_returns(make_selector("sre", weights=name), env, seeds)
            rows[name] = result
            report(
                f"{name}: return {result['mean_return']:.3f}, success {result['success']:.2f}, length {result['mean_length']:.2f}, "
                f"failed attempts {result['failed_attempts']}, first pick a premature target {result['premature_first_target']}"
            )
        summary = {"command": command, "transition": env.transition.name, "mdp": env.config(), "rows": rows}
    finally:
        env.close()
    if out is not None:
        write_text_atomic(out, json.dumps(summary, indent=1))
    return summary


# -- the learner -----------------------------------------------------------------------------------


def _value_parameters(network: SRENetwork) -> list[torch.nn.Parameter]:
    return list(network.value_head.parameters())


def _save_state(path: Path, state: dict[str, Any]) -> None:
    # through an open file, so the archive's inner folder is torch's fixed "archive", not the temporary name
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        torch.save(state, handle)


def train_ppo(
    config: PPOConfig,
    out: str | os.PathLike[str],
    init: str | os.PathLike[str] | None = None,
    model: str | SREConfig = "compact",
    command: str | None = None,
    progress: bool = True,
) -> dict[str, list]:
    """Fine-tune the SRE of configuration ``model`` (a name or an SREConfig) from ``init``
    (default: the shipped imitation weights); resumes from ``out/state.pt`` when it exists.
    Returns the curves. The learner runs on ``config.threads`` torch threads with torch's random
    generator seeded from ``config.seed``; both are as they were when it returns."""
    with torch_state_kept(config.threads):
        return _train_ppo(config, out, init, model, command, progress)


def _train_ppo(
    config: PPOConfig, out: str | os.PathLike[str], init: str | os.PathLike[str] | None, model: str | SREConfig, command: str | None, progress: bool
) -> dict[str, list]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    sre = model if isinstance(model, SREConfig) else sre_config(model)
    network = SRENetwork(sre)
    init_path = Path(init) if init is not None else default_weights()
    init_meta = load_checkpoint(init_path, network, SRE_KIND, sre.to_dict(), LEGACY_FIELDS)
    network.eval()
    reference = SRENetwork(sre)  # the initial policy, for reference_kl
    reference.load_state_dict(network.state_dict())
    reference.eval().requires_grad_(False)
    value_ids = set(map(id, _value_parameters(network)))
    optimiser = torch.optim.Adam(
        [
            {"params": [p for p in network.parameters() if id(p) not in value_ids], "lr": config.lr},
            {"params": _value_parameters(network), "lr": config.value_lr},
        ]
    )
    curves: dict[str, list] = {k: [] for k in CURVE_KEYS}
    start_iteration, next_episode, env_steps, wall_before = 0, config.first_episode, 0, 0.0
    state_path = out / "state.pt"
    if state_path.exists():
        state = torch.load(state_path, weights_only=True)
        network.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        curves, start_iteration, next_episode = state["curves"], state["iteration"], state["next_episode"]
        for key in CURVE_KEYS:  # a run started before a curve existed
            curves.setdefault(key, [float("nan")] * len(curves["iteration"]))
        env_steps = curves["env_steps"][-1] if curves["env_steps"] else 0
        wall_before = curves["wall_s"][-1] if curves["wall_s"] else 0.0
    record = {
        "command": command,
        "ppo": asdict(config),
        "model": sre.to_dict(),
        "init": portable_path(init_path),
        "init_sha256": sha256(init_path),
        "init_metadata": init_meta,
    }
    write_text_atomic(out / "ppo_config.json", json.dumps(record, indent=1, default=str))

    # Started before the learner's first forward pass, so the forked workers inherit no torch
    # thread pool (the evaluation's worker pool is made the same way).
    pool = WorkerPool(functools.partial(_worker_setup, sre, config.transition, config.executor, config.mdp, config.reward), config.workers)
    pool.start()
    started = time.perf_counter()
    try:
        for iteration in range(start_iteration, config.iterations):
            # 1. Rollouts with the current weights, episodes split over the workers.
            seeds = [split_seed("train", next_episode + i) for i in range(config.episodes_per_iteration)]
            next_episode += config.episodes_per_iteration
            weights = {k: v.detach().clone() for k, v in network.state_dict().items()}
            chunks = [seeds[w :: config.workers] for w in range(config.workers)]
            episodes, errors = [], []
            for result in sorted(pool.results(play_episodes, [(weights, chunk) for chunk in chunks]), key=lambda r: r.index):
                if result.value is None:  # the task itself failed (not one scene): training cannot go on without it
                    raise RuntimeError(f"iteration {iteration}: a rollout worker failed: {result.error}")
                episodes += result.value[0]
                errors += result.value[1]
            if not episodes:
                raise RuntimeError(f"iteration {iteration}: no episode could be played: {errors[:3]}")

            # 2. Advantages per episode (GAE), normalised over the round.
            advantages, returns = zip(*(gae(np.array(e.rewards), np.array(e.values), e.bootstrap, config.mdp.gamma, config.gae_lambda) for e in episodes))
            advantages, returns = np.concatenate(advantages), np.concatenate(returns)
            values = np.concatenate([e.values for e in episodes])
            observations = [o for e in episodes for o in e.observations]
            actions = torch.tensor([a for e in episodes for a in e.actions])
            old_log_probs = torch.tensor([p for e in episodes for p in e.log_probs], dtype=torch.float32)
            norm_adv = torch.tensor((advantages - advantages.mean()) / (advantages.std() + 1e-8), dtype=torch.float32)
            returns_t = torch.tensor(returns, dtype=torch.float32)
            inputs = [sre_inputs(o, sre) for o in observations]
            n_minibatches = max(1, len(inputs) // config.minibatch_size)
            with torch.no_grad():
                reference_log_probs = [
                    row[: inputs[i][2].shape[1]]
                    for chunk in np.array_split(np.arange(len(inputs)), n_minibatches)
                    for i, row in zip(chunk, masked_log_probs(reference(*stack_inputs([inputs[j] for j in chunk], sre))[0]))
                ]

            # 3. PPO epochs over minibatches (value head alone while warming up).
            warmup = iteration < config.value_warmup_iterations
            rng = np.random.default_rng([config.seed, iteration])
            stats_sum: dict[str, float] = {}
            batches, epochs_run = 0, 0
            for _ in range(config.epochs):
                epoch_kl, epoch_batches = 0.0, 0
                for idx in np.array_split(rng.permutation(len(inputs)), n_minibatches):
                    scene, target, objects, valid = stack_inputs([inputs[i] for i in idx], sre)
                    logits, new_values = network(scene, target, objects, valid)
                    log_probs = masked_log_probs(logits)
                    idx_t = torch.as_tensor(idx)
                    new_log_prob = log_probs.gather(1, actions[idx_t, None]).squeeze(1)
                    loss, stats = ppo_loss(
                        new_log_prob,
                        old_log_probs[idx_t],
                        norm_adv[idx_t],
                        new_values,
                        returns_t[idx_t],
                        masked_entropy(log_probs),
                        config.clip,
                        config.value_coef,
                        config.entropy_coef,
                    )
                    reference_rows = torch.full_like(log_probs, float("-inf"))
                    for position, i in enumerate(idx):
                        reference_rows[position, : len(reference_log_probs[i])] = reference_log_probs[i]
                    reference_kl = masked_kl(log_probs, reference_rows).mean()
                    loss = loss + config.reference_kl_coef * reference_kl
                    stats["reference_kl"] = float(reference_kl.detach())
                    optimiser.zero_grad()
                    if warmup:  # the value loss alone, into the value head alone
                        value_loss = ((new_values - returns_t[idx_t]) ** 2).mean()
                        grads = torch.autograd.grad(config.value_coef * value_loss, _value_parameters(network))
                        for parameter, grad in zip(_value_parameters(network), grads):
                            parameter.grad = grad
                    else:
                        loss.backward()
                    torch.nn.utils.clip_grad_norm_(network.parameters(), config.max_grad_norm)
                    optimiser.step()
                    for k, v in stats.items():
                        stats_sum[k] = stats_sum.get(k, 0.0) + v
                    batches += 1
                    epoch_kl += stats["approx_kl"]
                    epoch_batches += 1
                epochs_run += 1
                if not warmup and epoch_kl / epoch_batches > config.target_kl:
                    break  # KL early stop: the policy moved far enough from the one that sampled

            # 4. Curves and checkpoint.
            env_steps += len(inputs)
            wall = wall_before + time.perf_counter() - started
            row: dict[str, float] = {
                "iteration": iteration + 1,
                "env_steps": env_steps,
                "episodes": len(episodes),
                "wall_s": round(wall, 1),
                "return": float(np.mean([sum(e.rewards) for e in episodes])),
                "success": float(np.mean([e.success for e in episodes])),
                "episode_length": float(np.mean([len(e.rewards) for e in episodes])),
                **{k: v / batches for k, v in stats_sum.items()},
                "explained_variance": explained_variance(values, returns),
                "epochs_run": epochs_run,
                "scene_errors": len(errors),
            }
            for key in CURVE_KEYS:
                curves[key].append(row[key])
            provenance = {
                "command": command,
                "transition": config.transition,
                "iterations": iteration + 1,
                "env_steps": env_steps,
                "init_sha256": record["init_sha256"],
                "ppo": asdict(config),
            }
            weights_path = save_checkpoint(out / f"sre-{sre.name}.safetensors", network, SRE_KIND, sre.to_dict(), **provenance)
            if (iteration + 1) % config.snapshot_every == 0:
                save_checkpoint(out / "snapshots" / f"sre-{sre.name}-iter{iteration + 1:04d}.safetensors", network, SRE_KIND, sre.to_dict(), **provenance)
            _save_state(
                state_path,
                {
                    "model": network.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "iteration": iteration + 1,
                    "curves": curves,
                    "next_episode": next_episode,
                },
            )
            write_text_atomic(out / "curves.json", json.dumps(curves, indent=1))
            plot_curves(curves, "env_steps", PLOTTED, out / "curves.png", "environment steps", columns=3)
            if progress:
                print(
                    f"iter {iteration + 1}/{config.iterations}: steps {env_steps}, return {row['return']:.3f}, success {row['success']:.2f}, "
                    f"length {row['episode_length']:.2f}, entropy {row['entropy']:.3f}, kl {row['approx_kl']:.4f}, clip {row['clip_fraction']:.3f}, "
                    f"ev {row['explained_variance']:.2f}, epochs {epochs_run}, errors {len(errors)}, {wall:.0f} s -> {weights_path.name}",
                    flush=True,
                )
    finally:
        pool.close()
    return curves
