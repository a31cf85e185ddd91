"""`../shared/bench/published_synth.py` with the published trainer's `v1_multiscale` option on
(that script fixes it off): the published code in the recipe of `experiment --v1-multiscale`,
each scale's loss on that scale's frames. With motion masking on, the published trainer fails
there (it multiplies each scale's loss by the full-resolution consistency mask); this runs it
with the one change our trainer makes, the mask taken down to the scale (nearest). Same
arguments and environment as the script (STRIDE=1 for adjacent frames), plus BENCH, the folder
that holds it (default ../shared/bench beside the workspace):

  STRIDE=1 THREADS=1 CKPT=run.ckpt PYTHONPATH=VENV/manydepth-src VENV/bin/python \\
      scripts/published_synth_v1.py DATA STEPS 64 192 4 4500 SEED
"""
import inspect
import os
import sys
import textwrap
import types

# As the script does: the trainer imports the data sets, which need what it does not use.
sys.modules.setdefault("manydepth.datasets", types.ModuleType("manydepth.datasets"))
import manydepth.trainer as trainer  # noqa: E402

# The consistency mask at each loss's own resolution.
losses = textwrap.dedent(inspect.getsource(trainer.Trainer.compute_losses))
full = "outputs['consistency_mask'].unsqueeze(1))"
if losses.count(full) != 1:
    sys.exit(f"manydepth.trainer: expected one {full!r} in compute_losses")
losses = losses.replace(full, "F.interpolate(outputs['consistency_mask'].unsqueeze(1), "
                              "size=reprojection_loss_mask.shape[-2:], mode='nearest'))")
scope = dict(vars(trainer))
exec(compile(losses, trainer.__file__, "exec"), scope)
trainer.Trainer.compute_losses = scope["compute_losses"]

here = os.path.dirname(os.path.abspath(__file__))
bench = os.environ.get("BENCH", os.path.join(here, "..", "..", "shared", "bench"))
script = os.path.join(bench, "published_synth.py")
source = open(script).read()
switch = "v1_multiscale=False"
if source.count(switch) != 1:
    sys.exit(f"{script}: expected one '{switch}' in the trainer options, found {source.count(switch)}")
sys.argv[0] = script
exec(compile(source.replace(switch, "v1_multiscale=True"), script, "exec"), {"__name__": "__main__"})
