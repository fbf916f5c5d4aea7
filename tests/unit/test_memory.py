"""service/memory.py: torch's Adam without the compiler's import takes the same steps bit for bit; the allocator
settings take where the C library is glibc, and the release after a job hands the pages a job freed back."""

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


RELEASE = """
import json
from service.memory import configure_process, release
def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
ok = configure_process()
blocks = [bytes(4000) + bytes([i % 256]) for i in range(50_000)]  # about 200 MiB of malloc'd blocks
pin = bytes(4000) + b"pin"  # allocated after them: the heap's top stays in use, so free() alone keeps the pages
before = rss()
del blocks
freed = rss()
release()
print(json.dumps({"ok": ok, "before": before, "freed": freed, "released": rss()}))
"""


def test_release_hands_the_pages_a_job_freed_back_to_the_system():
    out = json.loads(subprocess.run([sys.executable, "-c", RELEASE], cwd=ROOT, capture_output=True, text=True,
                                    check=True).stdout)
    assert out["ok"]  # glibc took both settings
    assert out["freed"] > out["before"] - 50  # freed blocks below the heap's top stay resident...
    assert out["released"] < out["before"] - 150  # ...until release() trims them
    release()  # and in this process too
