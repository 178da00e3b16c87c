"""What a new process pays before its first action: importing the encoder, loading a checkpoint.

Every ``pih eval``, ``pih train`` and CLI command, and every evaluation, study and Ray worker, is
a new process. Two figures, each the median of ``REPEATS`` fresh ``python -c`` processes timed
from inside (interpreter start-up excluded):

- ``import pih.policies.encoders`` (torch and the ResNet18; no torchvision since session 14);
- loading a real ``resnet`` checkpoint (the fixed ``random`` encoder, trained one epoch on a tiny
  dataset) through :class:`pih.evaluate.CheckpointSource`, which builds the frozen oneDNN encoder
  as an evaluation does; then, apart, its first step of 2 envs;
- starting to train: ``pih.train.make_optimizer`` (:class:`pih.optim.LeanAdam`) on a controller's
  network, three steps and a state-dict round trip, as every training process does.

Each prints which of torchvision and ``torch._dynamo`` the process ended up importing: neither, now.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from common import Figure, load_average, temporary_cache, tiny_checkpoint, tiny_dataset

REPEATS = 3
CONTROLLER = "resnet"

_IMPORT = """
import json, sys, time
t = time.perf_counter()
import pih.policies.encoders
print(json.dumps({"seconds": time.perf_counter() - t,
                  "heavy": [m for m in ("torchvision", "torch._dynamo") if m in sys.modules]}))
"""

_LOAD = """
import json, sys, time
t = time.perf_counter()
from pathlib import Path
from pih.evaluate import CheckpointSource, EvalSettings, run_chunk
source = CheckpointSource(Path(sys.argv[1]))
policy = source.load()
loaded = time.perf_counter() - t
run_chunk(policy, source.env_config(), [0, 1], EvalSettings(episodes=2, batch=2, max_steps=1), None)
print(json.dumps({"seconds": loaded, "first_step": time.perf_counter() - t - loaded,
                  "heavy": [m for m in ("torchvision", "torch._dynamo") if m in sys.modules]}))
"""

_OPTIMIZER = """
import json, sys, time
import torch
from pih.policies.controllers import build_net, get_controller
from pih.train import TrainConfig, make_optimizer
net = build_net(get_controller("resnet+ee+ft-feat"), seed=0).head
x = torch.randn(256, net[0].in_features)
t = time.perf_counter()
optimizer = make_optimizer(net, TrainConfig(data="unused.hdf5", controller="resnet+ee+ft-feat", out="unused"),
                           torch.device("cpu"))
for _ in range(3):
    optimizer.zero_grad(set_to_none=True)
    net(x).pow(2).mean().backward()
    optimizer.step()
optimizer.load_state_dict(optimizer.state_dict())
print(json.dumps({"seconds": time.perf_counter() - t,
                  "heavy": [m for m in ("torchvision", "torch._dynamo") if m in sys.modules]}))
"""


def _fresh(code: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> list[Figure]:
    with temporary_cache(), tempfile.TemporaryDirectory(prefix="pih-bench-startup-") as tmp:
        root = Path(tmp)
        run_dir = tiny_checkpoint(tiny_dataset(root), CONTROLLER, root / "run")
        imports = [_fresh(_IMPORT) for _ in range(REPEATS)]
        loads = [_fresh(_LOAD, str(run_dir)) for _ in range(REPEATS)]
    optimizers = [_fresh(_OPTIMIZER) for _ in range(REPEATS)]
    load = load_average()
    heavy = (", ".join(sorted({m for r in imports + loads + optimizers for m in r["heavy"]}))
             or "neither torchvision nor torch._dynamo")
    note = f"median of {REPEATS} new processes; imported: {heavy}; load average {load:.1f}"
    return [
        Figure("import pih.policies.encoders, new process", statistics.median(r["seconds"] for r in imports), "s",
               note=note),
        Figure(f"load a {CONTROLLER} checkpoint (CheckpointSource.load), new process",
               statistics.median(r["seconds"] for r in loads), "s", note=note),
        Figure("then its first step of 2 envs",
               statistics.median(r["first_step"] for r in loads), "s", note=note),
        Figure("training's optimizer: build, 3 steps, state-dict round trip, new process",
               statistics.median(r["seconds"] for r in optimizers), "s", note=note),
    ]
