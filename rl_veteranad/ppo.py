"""``python -m rl_veteranad.ppo``: an alias of ``veteranad ppo``, whose code is ``rl_veteranad/train/ppo.py``."""

from rl_veteranad.train.ppo import main

if __name__ == "__main__":
    main()
