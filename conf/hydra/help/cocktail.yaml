# `python -m cocktail.main --help` and `python -m cocktail.verify --help` (Hydra's help template).
app_name: cocktail
header: |
  Cocktail: learn one small, robust, verifiable neural controller from several experts.

  python -m cocktail.main [group=option ...] [key=value ...]      the pipeline, or one stage of it
  python -m cocktail.verify verifier.path=FILE [key=value ...]    verify any controller file (ONNX or .pt)
  python -m cocktail.report PATH                                  aggregate run dirs into tables

  Examples:
    python -m cocktail.main system=cartpole                        every stage, into outputs/<date>/<time>
    python -m cocktail.main system=oscillator "expert=[paper_a,paper_b]"   the paper's mediocre experts
    python -m cocktail.main system=threed budget=smoke             a one-minute smoke test (numbers mean nothing)
    python -m cocktail.main system=inverted_pendulum               a Gymnasium (MuJoCo) plant, an SB3 expert + LQR
    python -m cocktail.main stage=evaluate hydra.run.dir=RUN       one stage, in an existing run dir
    python -m cocktail.main -m system=oscillator,threed seed=0,1,2 a sweep (Hydra multirun)

  Expert kinds (expert.NAME.kind): mlp, onnx, sb3 (Stable-Baselines3 zip), torchrl (saved actor), polynomial, lqr.
  Plants: dynamics: (a torch step), ode: (a right-hand side) or gym: (a Gymnasium env; docs/user_env.md).
  Stages (stage=...): all, plant, experts, switch, mix, distill, refine, direct, evaluate, export, verify, report.
  A run dir resumes where it stopped; fresh=true starts it afresh. stage=all uses two processes (parallel=false:
  one, e.g. in a sweep that already runs one job per core). Metrics: S_r = share of initial states whose
  trajectory stays in X for the whole horizon; e = mean over safe trajectories of sum_t |u(t)|; L = product of the
  layers' spectral norms. Docs: README.md, docs/.
footer: |
  Full config: add --cfg job. Hydra's own flags: --hydra-help. Full tracebacks: HYDRA_FULL_ERROR=1.
template: |
  ${hydra.help.header}
  == Config groups (group=option) ==

  $APP_CONFIG_GROUPS

  ${hydra.help.footer}
