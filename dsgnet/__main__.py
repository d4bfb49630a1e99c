"""``python -m dsgnet``: the ``dsgnet`` command (``torchrun --nproc-per-node N -m dsgnet train ...``)."""

from dsgnet.cli import main

main()
