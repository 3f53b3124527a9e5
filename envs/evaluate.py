"""``python -m envs.evaluate``: an alias of ``veteranad evaluate``, whose code is ``rl_veteranad/eval/evaluate.py``
(the benchmark is an application, a layer above the simulation; tests/test_layers.py allows an alias nothing else)."""

from rl_veteranad.eval.evaluate import main

if __name__ == "__main__":
    main()
