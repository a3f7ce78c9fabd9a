"""The closed-loop evaluation while training (``eval.world``): the model as it is at a step,
driven by the agent in episodes of the built-in world (``eval.split``, by default its tuning
split); the episodes' records under
``RUN/eval/during_training/step-NNNNNNN/`` and the figures for the run's log."""

from __future__ import annotations

from torch import nn

from fnav_train.evaluate.world import evaluate_in_world
from fnav_train.run.checkpoints import step_dir_name
from fnav_train.run.resolved import ResolvedRun
from fnav_train.serve.agent import run_agent
from fnav_train.train.distributed import DistributedContext

#: Where a run's closed-loop evaluations while training go.
DURING_TRAINING_DIR = "during_training"


def evaluate_during_training(model: nn.Module, run: ResolvedRun, context: DistributedContext, step: int,
                             precision) -> dict | None:
    """``eval``'s closed-loop figures of ``model`` at ``step`` (rank 0 evaluates, the other ranks
    wait; None there): the run's agent (:func:`fnav_train.serve.agent.run_agent`: its tokenizer,
    its prompts' history and pixel settings); its forward passes run under ``precision``. Uses no
    random state, so a resumed run is unchanged; the model is back in training mode after it."""
    settings, figures = run.config.eval, None
    if context.is_main:
        agent = run_agent(model, run, device=context.device, max_steps=settings.max_steps)
        out = run.directory / "eval" / DURING_TRAINING_DIR / step_dir_name(step)
        with precision:
            result = evaluate_in_world({"model": agent}, settings.world, settings.split, out,
                                       episodes=settings.episodes, max_steps=settings.max_steps, maps=0,
                                       progress=False, parallel=settings.parallel, report=context.print)
        model.train()
        summary = result["summaries"]["model"]
        figures = {"split": settings.split, "episodes": summary["episodes"],
                   **{key: summary[key] for key in ("success", "spl", "oracle_success", "distance_to_goal")}}
        context.print(f"step {step}: closed loop on {summary['episodes']} {settings.split} episodes: "
                      f"SR {summary['success']:.3f}, SPL {summary['spl']:.3f}, "
                      f"NE {summary['distance_to_goal']:.2f} m")
    context.barrier()
    return figures
