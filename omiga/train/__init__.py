"""Training and evaluation: the compiled update loop, the fit loop, evaluation, checkpoints and logs."""

from omiga.train.evaluate import EvaluationResult, Evaluator
from omiga.train.fit import FitResult, TrainConfig, fit
from omiga.train.run import evaluate_checkpoint, load_policy, open_dataset, train

__all__ = ["EvaluationResult", "Evaluator", "FitResult", "TrainConfig", "fit", "train", "evaluate_checkpoint",
           "load_policy", "open_dataset"]
