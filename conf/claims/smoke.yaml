# The claims benchmark's smoke size: every claim on the tiny presets' 16x16 scene, a few views and
# tens of steps, one scene and fewer axis values -- minutes on 2 cores (tests/test_claims.py runs it).
# The figures mean nothing at this size; the run checks that every claim runs and gets a table.
base: [data.num_val=2, data.num_test=3, eval.max_images=0, "controls=[baseline,restart]", "moe.top_k=[2]", moe.ensemble=false]
families:
  dense: [experiment=tiny]
  tensorf: [experiment=tiny_tensorf]
  hash: [experiment=tiny_hash]
scenes: [diffuse]
scene: diffuse
num_experts: 2
ensemble_experts: [2, 3]
topk_experts: 3
gate_resolutions: [4]
gate_kinds: [linear, switch]
lambdas: [0.0, 1.0e-3]
