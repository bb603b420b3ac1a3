"""Training the visuomotor model on the shards: the loop with its resume state, the optimiser and
schedule, the batch stream, and DDP. The `train` stage (pipeline/train.py) calls `train()`."""

from model.training.batches import Batches, to_device
from model.training.distributed import Dist, init_distributed
from model.training.loop import LOSS_KEYS, Outcome, build_tokenizer, train
from model.training.optim import make_optimizer, make_scheduler, warmup_factor
from model.training.params import TrainParams
from model.training.state import STATE_FILE, read_state

__all__ = [
    "Batches",
    "Dist",
    "LOSS_KEYS",
    "Outcome",
    "STATE_FILE",
    "TrainParams",
    "build_tokenizer",
    "init_distributed",
    "make_optimizer",
    "make_scheduler",
    "read_state",
    "to_device",
    "train",
    "warmup_factor",
]
