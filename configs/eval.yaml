# python -m envs.evaluate: closed-loop benchmark (DESIGN.md section 5, closed-loop metrics).
# Flags of the same name override these; trailing key=value arguments override `env`.
episodes: 50                  # per scenario, the first seeds of `split`
workers: 2                    # episode worker processes; 1 runs in-process
scenarios: [highway, merge, roundabout, intersection]
split: test                   # seed split of the env configs (seed_splits); the benchmark uses test only
out: runs/eval                # results go to <out>/<name>/
env:                          # env-config overrides for every scenario
  compute_labels: false       # BEV / box labels are training targets; no policy reads them, so skip their cost
