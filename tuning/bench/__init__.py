"""``dobjax bench``: rollout throughput, gradient cost, memory and compile time, side by side.

Everything runs the DOB closed loop of the paper's scenario (``dobjax.paper.setups()["dob"]``,
dt = 1e-3) on batches whose plant parameters are spread +-10% per scenario
(:func:`tuning.bench.cases.make_batch`). :func:`tuning.bench.harness.run_bench` measures, on
this machine:

1. forward throughput (scenario-steps per second) of dobjax and of the independent baselines
   of :mod:`tuning.bench.baselines` (numpy RK4 over the batch, ``solve_ivp`` DOP853 per
   scenario, diffrax RK4 vmapped, the last only if diffrax imports), each baseline's state
   trajectory first checked against ``dobjax.simulate``'s
   (:mod:`tuning.bench.agreement`; a baseline that fails is refused). dobjax runs twice
   (:data:`tuning.bench.cases.OUTPUTS`): ``"final_state"`` (``jit(vmap(simulate))`` recording
   ``SaveFinal``, the same work as the baselines: integrate the closed loop to the horizon)
   and ``"summary"`` (recording ``SaveSummary``, the path of evaluation: also the control's
   time derivative and every metric at every step);
2. ``value_and_grad`` of the tuner's tracking cost (``tuning.objective``, gains through
   ``make_dob_gains``, checkpointed as ``dobjax tune`` runs it: ``"auto"``) as a ratio to the
   cost alone (the forward pass of the same function: ``ratio``) and to the summary;
3. the peak memory of that gradient, checkpointed and not, each case in a fresh process
   (the kernel's peak resident size during the call above the size before it, with XLA's
   own estimate of temp + argument + output bytes; a case whose estimate exceeds the limit
   is not run);
4. cold and warm compile time of the forward rollout and of the tuning step
   (``tuning.methods.adam.make_step``), each in a fresh process with the command line's persistent
   compilation cache: empty folder, then the folder the cold run filled;
5. float32 throughput and its deviation from float64;
6. per plant, from its config (the arm's defaults and ``configs/urdf_planar3.json``, a URDF
   robot): forward and gradient throughput and compile time of its own loop and start gains
   (worker ``plants``, run from the repository's root).

The modules, one job each: :mod:`~tuning.bench.cases` (the batches and the programs measured),
:mod:`~tuning.bench.baselines` and :mod:`~tuning.bench.agreement` (the independent
implementations and the check that admits them), :mod:`~tuning.bench.machine` (the machine and
its memory), :mod:`~tuning.bench.workers` (the measurements that need a fresh process),
:mod:`~tuning.bench.harness` (the run) and :mod:`~tuning.bench.report` (its tables).

Timings are the best of a few warm runs. Nothing here is used by tests as a timing.
Each fresh-process case is also a command of its own, ``python -m tuning.bench KIND PARAMS``
(JSON parameters; it prints one ``BENCH_RESULT`` line): ``memory``, ``compile_rollout``,
``compile_tune_step``, and ``grad_split``, which is not part of the run: it times the gradient's
forward pass (``jax.vjp``) and backward pass (the pullback) apart, beside the cost, e.g.
``python -m tuning.bench grad_split '{"batch":1024,"horizon":1.0,"dt":0.001}'``.

This package imports nothing at its top, so that ``python -m tuning.bench`` configures JAX
(:mod:`tuning.runtime`) before JAX is first imported.
"""
