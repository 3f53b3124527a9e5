"""``python -m rl_veteranad.pretrain``: an alias of ``veteranad pretrain``, whose code is
``rl_veteranad/train/pretrain.py``."""

from rl_veteranad.train.pretrain import main

if __name__ == "__main__":
    main()
