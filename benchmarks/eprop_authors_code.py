"""The authors' e-prop code and ours on the same targets: the fidelity check of issue 16.

Their code (IGITUGraz/RapidLearningInMemoryComputing, ``online_learning_robot/``) runs in its own
TensorFlow environment; this script never unpickles their file there. Three steps:

    # 1. here: their released weights as plain arrays (read by our allow-list unpickler)
    python benchmarks/eprop_authors_code.py weights runs/authors/weights.npz
    # 2. in an environment with tensorflow-cpu==2.15.0, numpy<2, matplotlib and tqdm:
    TFENV/bin/python benchmarks/eprop_authors_code.py theirs --code REPO/online_learning_robot \\
        --weights runs/authors/weights.npz --batches 10 --seed 1 --out runs/authors/theirs.npz
    # 3. here: our networks on their targets, and on as many of our own
    python benchmarks/eprop_authors_code.py compare runs/authors/theirs.npz \\
        --checkpoint runs/authors/eprop.pt

Step 2 runs their model with their defaults (main.py's parser), PCM noise and quantisation off,
on their target generator, and saves the targets, their position code and their outputs before
and after the one update. Step 3 feeds exactly those inputs to our networks; the outputs must
agree to float32 rounding, and the ω RMSE on the targets that stay within the joint limits is
the figure their README quotes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

AUTHORS_PICKLE = "../shared/authors-checkpoints/robot-eprop.pickle"
BATCH = 90


def _weights(args: argparse.Namespace) -> None:
    from l2l.authors import read_authors_weights

    np.savez(args.out, **read_authors_weights(args.pickle))
    print(f"wrote {args.out}")


def _theirs(args: argparse.Namespace) -> None:
    """Their model and generator (TensorFlow); nothing of this project is imported."""
    sys.path.insert(0, str(Path(args.code).resolve()))
    import tensorflow as tf
    from datasets.trajectories import BrownianTrajectoriesScorbot
    from functional.lif import LIFParameters
    from main import parser
    from model.l2l_trainee_lsg import L2LTraineeLSG, RegularizationParameters

    tf.random.set_seed(args.seed)
    np.random.seed(args.seed)
    a = parser.parse_args([])
    dataset = BrownianTrajectoriesScorbot(
        batch_size=BATCH,
        trajectory_length=a.trajectory_length,
        clock_input_size=a.clock_input_size,
        coordinate_input_size=a.coordinate_input_size,
        num_joints=a.num_joints,
        joints=a.joints,
        lsg_timesteps_per_trainee_timestep=a.lsg_timesteps_per_trainee_timestep,
        window_length=a.window_length,
        step_size=a.step_size_brownian,
        seed=a.dataset_seed,
    )

    def lif(prefix: str) -> LIFParameters:
        p = {k: getattr(a, f"{prefix}_{k}") for k in ("thr", "tau", "tau_o", "refractory_time")}
        damp = getattr(a, f"{prefix}_dampening_factor")
        return LIFParameters(p["thr"], p["tau"], p["tau_o"], damp, p["refractory_time"])

    model = L2LTraineeLSG(
        dataset=dataset,
        clock_input_size=a.clock_input_size,
        coordinate_input_size=a.coordinate_input_size,
        lsg_size=a.lsg_size,
        trainee_size=a.trainee_size,
        output_size=a.num_joints,
        lsg_output_size=a.lsg_output_size,
        noise_trainee=False,
        quantize_trainee=False,
        learning_rate_inner=a.learning_rate_inner,
        alif_fraction_lsg=a.alif_fraction_lsg,
        trainee_w_out_scaling_factor=a.trainee_w_out_scaling_factor,
        smooth_output=a.smooth_output,
        output_angles=a.output_angles,
        use_scorbot=a.use_scorbot,
        scorbot_joints=a.joints,
        lsg_params=lif("lsg"),
        trainee_params=lif("trainee"),
        reg_params=RegularizationParameters(
            a.target_rate_trainee,
            a.target_rate_lsg,
            a.regularization_factor_trainee,
            a.regularization_factor_lsg,
        ),
    )
    model.set_weights(dict(np.load(args.weights)))
    keys = ("code", "position_m", "omega", "angles", "after", "before")
    saved: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for i in range(args.batches):
        data = dataset.get_data()
        result = model.test(data=data)
        for key, value in zip(keys, (*data[:4], result[1], result[2]), strict=True):
            saved[key].append(np.asarray(value))
        print(f"batch {i + 1}/{args.batches}", flush=True)
    np.savez(args.out, **{k: np.concatenate(v) for k, v in saved.items()})
    print(f"wrote {args.out}")


def _rmse(omega: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.sqrt(((omega - target) ** 2).mean(1))  # (B, 2) per trajectory and joint


def _compare(args: argparse.Namespace) -> None:
    import torch

    from l2l.eprop.checkpoint import read_checkpoint
    from l2l.eprop.evaluate import networks_from
    from l2l.eprop.natural_eprop import run_episode
    from l2l.eprop.task import TaskBatch, TaskConfig, clock, position_code, sample_tasks
    from l2l.robot import forward_kinematics, integrate_velocity, within_limits

    torch.set_num_threads(args.threads)
    d = np.load(args.theirs)
    state = read_checkpoint(args.checkpoint)
    trainee, lsg = networks_from(state)
    n, steps = d["omega"].shape[:2]
    theirs = TaskBatch(
        torch.from_numpy(d["omega"]),
        torch.from_numpy(d["angles"]),
        torch.from_numpy(d["position_m"]),
        torch.cat([clock(steps).expand(n, -1, -1), torch.from_numpy(d["code"])], -1),
    )
    # their generator clips the angles at the limits: keep the targets that never reach one
    safe = within_limits(integrate_velocity(theirs.omega, clamp=False)).numpy()
    with torch.no_grad():
        ep = run_episode(trainee, lsg, theirs)
        before = trainee.velocities(ep.first.z).numpy()
        after = ep.omega.numpy()
        own = sample_tasks(
            int(safe.sum()),
            torch.Generator().manual_seed(args.seed),
            TaskConfig(**state["config"]["task"]),
        )
        own_after = run_episode(trainee, lsg, own).omega.numpy()

    def fmt(e: np.ndarray) -> str:
        return f"{e.mean(0)[0]:.4f} / {e.mean(0)[1]:.4f} (median {np.median(e[:, 1]):.4f})"

    print(f"{n} targets of their generator, {safe.sum()} within the joint limits")
    high = (d["position_m"][safe].max(1) >= 1.0).any(-1).mean()
    own_high = (forward_kinematics(own.angles).amax(1) >= 1.0).any(-1).float().mean()
    print(
        f"targets within the limits with a coordinate ≥ 1 m (where the binary code wraps): "
        f"{high:.1%} of theirs, {own_high:.1%} of ours"
    )
    print(
        f"output before the update, max |ours − theirs|: {np.abs(before - d['before']).max():.2e}"
    )
    code = position_code(torch.from_numpy(d["position_m"]), "binary").numpy()
    wrong = code != d["code"]
    print(
        f"our binary code of their positions: {wrong.any((1, 2)).sum()} of {n} trajectories "
        f"differ from theirs ({wrong.sum()} of {wrong.size} bits)"
    )
    diff = np.abs(after - d["after"]).max(-1)  # (B, T)
    gap = diff.max(1)
    apart = np.flatnonzero(gap >= 1e-4)
    print(
        f"output after the update: {n - len(apart)} of {n} trajectories agree within 1e-4 "
        f"rad/s (median max |ours − theirs| {np.median(gap):.1e}); the others part at steps "
        f"{[int(np.argmax(diff[i] >= 1e-4)) for i in apart]} (largest {gap.max():.3f})"
    )
    print("ω RMSE after the update, base / shoulder [rad/s] (median of the shoulder):")
    print(f"  their code, their targets: {fmt(_rmse(d['after'], d['omega'])[safe])}")
    print(f"  our code,   their targets: {fmt(_rmse(after, d['omega'])[safe])}")
    print(
        f"  our code,   {safe.sum()} of our targets (seed {args.seed}): "
        f"{fmt(_rmse(own_after, own.omega.numpy()))}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    steps = parser.add_subparsers(dest="step", required=True)
    w = steps.add_parser("weights", help="their pickle as an .npz (allow-list unpickler)")
    w.add_argument("out")
    w.add_argument("--pickle", default=AUTHORS_PICKLE)
    w.set_defaults(func=_weights)
    t = steps.add_parser("theirs", help="run their code (TensorFlow) and save targets and outputs")
    t.add_argument("--code", required=True, help="their online_learning_robot directory")
    t.add_argument("--weights", required=True, help="the .npz of step 1")
    t.add_argument("--batches", type=int, default=10, help=f"batches of {BATCH} targets")
    t.add_argument("--seed", type=int, default=1)
    t.add_argument("--out", required=True)
    t.set_defaults(func=_theirs)
    c = steps.add_parser("compare", help="our networks on their targets, and on ours")
    c.add_argument("theirs", help="the .npz of step 2")
    c.add_argument(
        "--checkpoint", default="runs/authors/eprop.pt", help="l2l eprop import's bundle"
    )
    c.add_argument("--seed", type=int, default=1234, help="seeds our own targets")
    c.add_argument("--threads", type=int, default=1)
    c.set_defaults(func=_compare)
    args = parser.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
