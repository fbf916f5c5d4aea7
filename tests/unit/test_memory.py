"""service/memory.py: torch's Adam without the compiler's import takes the same steps bit for bit; the allocator
settings and the release after a job run where the C library is glibc."""

from __future__ import annotations

import json
import subprocess
import sys

from service.memory import release
from tests.helpers.paths import ROOT

TRAJECTORY = """
import json, sys
import torch
if sys.argv[1] == "eager":
    from service.memory import configure_process, eager_optimisers
    configure_process()
    assert eager_optimisers() == 0  # resolved once
torch.manual_seed(0)
x = torch.randn(40, 7, dtype=torch.float64, requires_grad=True)
y = torch.randn(40, 7, dtype=torch.float32, requires_grad=True)
opt = torch.optim.Adam([x, y], lr=0.02)
for _ in range(60):
    loss = ((x.sin() - 0.3) ** 2).sum() + (y.float().cos() * y).sum()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
print(json.dumps({"x": x.detach().numpy().tolist(), "y": y.detach().numpy().tolist(),
                  "compiler": "torch._dynamo" in sys.modules, "grad": torch.is_grad_enabled()}))
"""


def run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", TRAJECTORY, mode], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


def test_adam_without_the_compiler_takes_the_same_steps():
    plain, eager = run("plain"), run("eager")
    assert plain["compiler"] and not eager["compiler"]
    assert eager["x"] == plain["x"] and eager["y"] == plain["y"]  # the same floats, bit for bit
    assert eager["grad"]


def test_release_runs_here():
    release()  # gc and malloc_trim (configure_process is exercised in the subprocess above)
