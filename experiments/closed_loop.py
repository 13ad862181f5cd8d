"""Closed-loop success of the planners with trained checkpoints, with 95% Wilson intervals.

    python -m experiments.closed_loop --ckpt checkpoints/drawer --env drawer --planners select,guided \
        --episodes 100 --language-split heldout_paraphrase --out experiments/results/closed_loop_drawer.json

Episodes run batched (``--batch`` at a time) in one compiled MPC program per planner. Instructions are rendered in
the chosen language split (held-out paraphrases by default), on scene split ``--split``.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np
from scipy import special

import envs
from experiments.common import provenance, write_json
from jvf import evaluate, mpc, planners
from jvf.planners.guided import GUIDE_SCORES


def rollouts_per_plan(cfg) -> int:
    """World-model rollouts of H steps one plan runs to rank its candidates, the compute RQ2 compares planners at:
    select K, CEM K x iterations, guided K x (num_steps + 1), num_steps of them with a backward pass (one per flow step
    for the guidance gradient, then the scoring). The one rollout of the chosen chunk for the logged values is left
    out, as it is the same for every planner."""
    if isinstance(cfg, planners.CEMConfig):
        return cfg.K * cfg.iterations
    if isinstance(cfg, planners.GuidedConfig):
        return cfg.K * (cfg.num_steps + 1)
    return cfg.K


def plan_summary(res: dict, execute: int) -> dict:
    """What the chosen chunks were, from a Runner.run result, over the plans of episodes still running and not fallen
    back (a finite chosen score): the mean of the chosen chunk's predicted value at its imagined end state
    (``predicted_values[:, -1]``: the value's success logit; the image energy for an image-goal planner), which is
    the planner's ranking score unless that subtracts a disagreement penalty or is the trajectory objective's sum,
    and its sigmoid, split by whether the episode ended in success (a model that rates failing episodes' chunks as
    likely successes is being fooled), and the mean |xyz| and |gripper| command of the executed actions. Sums, so
    batches add up; summary_means turns them into means."""
    out = {"plans": 0, "logit_sum": 0.0, "prob_sum": 0.0, "prob_sum_success": 0.0, "plans_success": 0,
           "prob_sum_failure": 0.0, "plans_failure": 0, "xyz_abs_sum": 0.0, "gripper_abs_sum": 0.0, "actions": 0}
    ok = np.asarray(res["success"], bool)  # [E] final success
    for rec in res["records"]:
        live = ~np.asarray(rec["done_before"], bool)  # [E]
        live &= np.isfinite(np.asarray(rec["chosen_score"], np.float64))  # [E] a fallback chunk has score -inf
        score = np.asarray(rec["predicted_values"], np.float64)[:, -1]  # [E] the value at the imagined end state
        live &= np.isfinite(score)
        prob = special.expit(score)  # [E] sigmoid
        out["plans"] += int(live.sum())
        out["logit_sum"] += float(score[live].sum())
        out["prob_sum"] += float(prob[live].sum())
        for name, m in (("success", live & ok), ("failure", live & ~ok)):
            out[f"prob_sum_{name}"] += float(prob[m].sum())
            out[f"plans_{name}"] += int(m.sum())
        act = np.asarray(rec["chunk"])[:, :execute]  # [E, execute, 7]
        ran = live[:, None] & ~np.asarray(rec["ended_exec"], bool)  # [E, execute]
        out["xyz_abs_sum"] += float(np.abs(act[..., :3])[ran].sum())
        out["gripper_abs_sum"] += float(np.abs(act[..., 6])[ran].sum())
        out["actions"] += int(ran.sum())
    return out


def summary_means(tot: dict) -> dict:
    """Summed plan_summary -> means (None where nothing was counted)."""
    def mean(a, n):
        return tot[a] / tot[n] if tot[n] else None
    return {"plans": tot["plans"], "chosen_logit_mean": mean("logit_sum", "plans"),
            "chosen_success_prob_mean": mean("prob_sum", "plans"),
            "chosen_success_prob_mean_succeeded_episodes": mean("prob_sum_success", "plans_success"),
            "chosen_success_prob_mean_failed_episodes": mean("prob_sum_failure", "plans_failure"),
            "executed_abs_xyz_mean": None if not tot["actions"] else mean("xyz_abs_sum", "actions") / 3,
            "executed_abs_gripper_mean": mean("gripper_abs_sum", "actions")}


def chosen_plans(tot: dict, image_goal: bool) -> dict:
    """summary_means, but for an image-goal planner (cem-image), whose score is -L1 to the goal latent and not a
    success logit, only the mean score and the executed commands."""
    m = summary_means(tot)
    if not image_goal:
        return m
    return {"plans": m["plans"], "chosen_image_score_mean": m["chosen_logit_mean"],
            "executed_abs_xyz_mean": m["executed_abs_xyz_mean"],
            "executed_abs_gripper_mean": m["executed_abs_gripper_mean"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.closed_loop", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="drawer")
    ap.add_argument("--split", default="train")
    ap.add_argument("--language-split", default="heldout_paraphrase")
    ap.add_argument("--planners", default="select,guided")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--execute", type=int, default=2)
    ap.add_argument("--cem-iterations", type=int, default=10,
                    help="cem only: CEM iterations per plan (K x this many world-model rollouts per plan)")
    ap.add_argument("--cem-scale", default="vjepa2", choices=mpc.CEM_SCALES,
                    help="cem only: V-JEPA 2-AC's std and bounds (std 0.05 in xyz, 1 on the gripper), or the training "
                         "data's (std = the per-dimension action std the prior was fitted to, bounds |mean| + 3 std)")
    ap.add_argument("--guidance", type=float, default=mpc.GUIDE_ALPHA,
                    help="scale of guided sampling's alpha (raw action units)")
    ap.add_argument("--candidate-batch", type=int, default=None,
                    help="guided only: candidates guided at once per env (bounds memory; same plan)")
    ap.add_argument("--guide-schedule", default=mpc.GUIDE_SCHEDULE, choices=("constant", "linear", "cosine"),
                    help="guided: alpha(tau) = --guidance times this ramp (jvf.flow.AlphaSchedule)")
    ap.add_argument("--guide-dims", default="all", choices=("all", "xyz", "xyz_gripper"),
                    help="guided: the action dimensions the guidance gradient moves")
    ap.add_argument("--at-clean-estimate", action="store_true",
                    help="guided: take the value gradient at the flow's clean estimate (through the flow network)")
    ap.add_argument("--guide-score", default=None, choices=GUIDE_SCORES,
                    help="guided: guide with the value logit, or with log sigmoid(logit), the log-probability of "
                         f"success (default jvf.mpc.GUIDE_SCORE, {mpc.GUIDE_SCORE!r}, with the terminal objective)")
    ap.add_argument("--trust-radius", type=float, default=None,
                    help="guided: keep each guided sample within this fraction of the action bounds of the unguided "
                         "prior sample from the same noise")
    ap.add_argument("--objective", default="terminal", choices=("terminal", "trajectory", "image"),
                    help="select, guided and cem: what scores a candidate; 'image' is B1's energy, the L1 distance of "
                         "the imagined final latent to the scripted expert's goal frame (cem-image and cem-lang always "
                         "use it). Select with 'image' ranks flow-prior candidates by B1's objective")
    ap.add_argument("--disagreement-penalty", type=float, default=0.0,
                    help="select, guided and cem: score minus this times the value ensemble's disagreement (for "
                         "cem an exploitation guard on every sample)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-replans", type=int, default=None,
                    help="diagnostics: stop every episode after this many re-plans (success then counts only what "
                         "happened by then; the result records max_replans)")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--log-dir", default=None, help="also write one MCAP log per episode here")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.env not in envs.ENV_NAMES:
        print(f"error: unknown env {args.env!r}; known: {', '.join(envs.ENV_NAMES)}", file=sys.stderr)
        return 2
    if args.max_replans is not None and args.max_replans < 1:
        print(f"error: --max-replans must be at least 1, got {args.max_replans}", file=sys.stderr)
        return 2
    embed = None
    if args.text_table:
        from jvf.language import TextTable

        embed = TextTable(args.text_table).embed
    env = envs.make(args.env, args.split)
    results = {}
    prov = provenance()  # at start: the revision of the code that runs, whatever is committed meanwhile

    def save():  # after every batch, so a run cut short by a time limit keeps every finished batch
        write_json(args.out, {"provenance": prov, "env": args.env, "split": args.split,
                              "language_split": args.language_split, "seed": args.seed, "ckpt": args.ckpt,
                              "results": results})

    for planner in [p for p in args.planners.split(",") if p]:
        kw = {"disagreement_penalty": args.disagreement_penalty} if planner in ("select", "guided", "cem") else {}
        if planner in ("cem",) + mpc.IMAGE_GOAL_PLANNERS:
            kw.update(iterations=args.cem_iterations, cem_scale=args.cem_scale)
        if planner == "guided":
            kw.update(guidance=args.guidance, candidate_batch=args.candidate_batch, guide_schedule=args.guide_schedule,
                      guide_dims=args.guide_dims, at_clean_estimate=args.at_clean_estimate,
                      guide_score=args.guide_score, trust_radius=args.trust_radius)
        try:
            agent = mpc.load_agent(args.ckpt, planner, K=args.K, objective=args.objective, **kw)
        except (mpc.AgentError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=args.execute,
                                                     image_size=agent.encoder.cfg.image_size))
        succ, steps, iters = [], [], []
        outcomes = {}  # summed mpc.episode_outcomes over the batches
        plans = {}  # summed plan_summary over the batches
        goals_reached = 0  # cem-image: episodes whose goal image shows the instruction met (the expert reached it)
        t0 = time.perf_counter()
        done = 0
        while done < args.episodes:
            n = min(args.batch, args.episodes - done)
            note = " (this batch compiles the MPC program)" if done == 0 else ""
            print(f"[jvf] {planner}: episodes {done}..{done + n - 1}{note}", flush=True)
            res = runner.run(jax.random.fold_in(jax.random.key(args.seed), done), n,
                             language_split=args.language_split, text_embed=embed, max_replans=args.max_replans)
            succ.extend(res["success"].tolist())
            steps.extend(res["steps"].tolist())
            iters.extend(res["iteration_seconds"][1:] if done == 0 else res["iteration_seconds"])
            if args.log_dir:
                mpc.write_episode_logs(res, f"{args.log_dir}/{planner}", env_name=args.env, split=args.split,
                                       planner=planner, execute=args.execute, image_size=runner.cfg.image_size,
                                       force=True, start_index=done)
            for name, v in mpc.episode_outcomes(res).items():
                outcomes[name] = outcomes.get(name, 0) + v
            for name, v in plan_summary(res, args.execute).items():
                plans[name] = plans.get(name, 0) + v
            if "goal" in res and "reached" in res["goal"]:
                goals_reached += int(np.sum(res["goal"]["reached"]))
            done += n
            k = int(np.sum(succ))
            lo, hi = evaluate.wilson(k, len(succ))
            results[planner] = {"success_rate": k / len(succ), "successes": k, "episodes": len(succ),
                                "wilson95": [lo, hi], "mean_steps": float(np.mean(steps)),
                                "wall_seconds": time.perf_counter() - t0,
                                "iteration_ms_mean": 1e3 * float(np.mean(iters)) if iters else None,
                                "batch": args.batch, "K": agent.planner_cfg.K, "execute": args.execute,
                                "wm_rollouts_per_plan": rollouts_per_plan(agent.planner_cfg),
                                "planner_config": repr(agent.planner_cfg), "complete": done >= args.episodes,
                                "outcomes": dict(outcomes), "chosen_plans": chosen_plans(plans, runner.image_goal),
                                "max_replans": args.max_replans,
                                **({"goal_images_reached": goals_reached}
                                   if runner.image_goal and not runner.lang_goal else {})}
            save()
        print(f"[jvf] {planner}: {k}/{len(succ)} = {k / len(succ):.3f} (95% CI {lo:.3f}-{hi:.3f}); episodes in which "
              f"another instruction of the task held: {outcomes['same_task_other']} ({outcomes['same_task_other_only']} "
              f"without the own one), another task's: {outcomes['other_task']}", flush=True)
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
