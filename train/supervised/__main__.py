"""``python -m train.supervised …``: the ``train`` subcommand's options, the module that torchrun launches.

``torchrun --nproc_per_node=2 -m train.supervised --scenario kitti-mono --roles forward`` runs
``kalpose train`` on two gloo ranks; ``python -m train.supervised ship-weights …`` is
``kalpose ship-weights``. This entry script sits above the command line
(:mod:`train.supervised_cli`), which in turn imports the trainer: nothing in the package imports it.
"""

import sys

from train.supervised_cli import main

if __name__ == "__main__":
    sys.exit(main())
