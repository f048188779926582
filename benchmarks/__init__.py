"""The benchmarks: measurements of fdn and synth, recorded in benchmarks/results/<name>.json.

A packaged part of the project (pyproject.toml) with the API below, above fdn, synth and
fdn_cli: it imports them, nothing of them imports it (tests/test_bench_common.py checks).
Each module is run as ``python -m benchmarks.NAME`` (``main(argv) -> int``) from the root of
a checkout: the records go to the tree's benchmarks/results/ (clean commits only, through
:func:`benchmarks.common.write_json`), rendered sets and training runs to benchmarks/work/
(resumable, ignored by git). The package installs the code, not the records.

Two kinds, shared code in ``common`` (commit, machine, atomic records, timing, FLOP counts):

- **speed benchmarks**, how fast on this machine (medians of repeats; ``make bench``):
  ``bench_geometry`` (geometry.json), ``bench_render`` (render.json), ``bench_nn``
  (nn.json), ``bench_train`` (train_speed.json; ``--against REV`` times an older commit's
  tree), ``bench_export`` (export.json), and ``step_timer``, the step / inference timing
  that bench_train runs in both trees: it uses only the fdn names of ``step_timer.FDN_API``,
  frozen for older commits (tests/test_bench_train.py fails when one moves or changes);
- **experiments**, what the method achieves against ground truth (trained models;
  ``make absrel``): ``absrel`` (the Abs Rel benchmark, the oracle ladder, sweeps, the
  ablation over seeds, ``--check``), ``resolution`` (why the method depends on the input
  resolution), ``gate`` (the regression gate of the published model, published.json) and
  ``suite`` (the frozen suite's results table, suite_v1.json, through ``fdn score``);
  ``camera_fit`` records the conversion fit between camera models (camera_fit.json) and
  ``camera_models`` the learning gate through each of them (camera_models.json).
  Writing the published model is not a benchmark's: ``fdn publish`` (fdn_cli/publish.py).

The API, which the tests import (change it with them):

- ``common``: ROOT, RESULTS, commit, machine, scrub_paths, write_json, time_repeats, t_interval,
  time_alternating, timing_record, count_flops, gemm_peak;
- ``step_timer``: FDN_API, FixedDataset, synthetic_batch, perturb_offsets, make_trainer,
  make_inference, synced, measure (and the script: ``python benchmarks/step_timer.py``);
- every ``bench_*``: ``main(argv)``, ``--out PATH`` for a record elsewhere;
  ``bench_train``: bench_train_step, bench_against, exported_tree;
- ``absrel``: DATASETS, WORK, render, render_config_text, parse_variants, summarise_seeds, compare_seeds,
  summary_markdown;
- ``resolution``: flow_bands, landscape, gradient_shares, truth_or_prediction, breakdown;
- ``gate``: RECORD, TOLERANCE, GATE_DATASET, GATE_KEYS, render_gate, evaluate_weights,
  drift, check.
- ``suite``: WORK, predict_published, write_baselines, spread, rerender_check.
- ``camera_fit``: main (the Kannala-Brandt fit of the front camera, camera_fit.json);
- ``camera_models``: cameras, gate (the learning gate through every camera model, camera_models.json);
- ``gate`` also holds LEARNING_GATE_SET, LEARNING_GATE_STEPS (tests/test_learning_gate.py's set).

The tests also reach two internal helpers, ``bench_train._env`` and ``resolution._snippets``.
"""

import fdn  # noqa: F401  first, before any benchmark imports torch: fdn sets torch's allocator environment
