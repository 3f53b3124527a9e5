# python -m rl_veteranad.eval.evaluate: closed-loop benchmark (docs/design.md section 5, closed-loop metrics).
# Flags of the same name override these; trailing key=value arguments override `env`.
episodes: 50                  # per scenario, the first seeds of `split`
workers: 2                    # episode worker processes; 1 runs in-process
worker_timeout_s: 120         # [s] no episode finished for this long: a worker hung, its pool is killed and the
                              # unfinished episodes run again (twice at most); an episode takes 2-10 s here
scenarios: [highway, merge, roundabout, intersection]
split: test                   # seed split of the env configs (seed_splits); the benchmark uses test only
out: runs/eval                # results go to <out>/<name>/
env:                          # env-config overrides for every scenario
  compute_labels: false       # BEV / box labels are training targets; no policy reads them, so skip their cost
mode: closed-loop             # closed-loop: drive episodes; open-loop: score plans on stored frames (NAVSIM's way)
open_loop:                    # --mode open-loop: the stored frames, PDM-Closed's drives of the first seeds of `split`
  data: data/open_loop_test   # made there once (rl_veteranad.data format), reused while the env config matches
  episodes: 10                # expert episodes per scenario (--open-loop-episodes)
