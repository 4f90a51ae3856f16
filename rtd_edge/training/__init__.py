"""``rtd-edge train``: a recipe (rtd_edge/training/recipes.py), resumable to the step, on a CPU, a GPU,
or several processes.

Loss: cross-entropy + soft Dice; optimizer Adam; batch 16. ``--recipe paper`` is the authors'
released code (learning rate 1e-4 with its linear decay, dropout 0.1, 256x256, early stopping
after 5 epochs without a lower validation loss); ``--recipe cpu`` is the small-budget recipe
this project measured (warm-up plus cosine at 1e-3, no dropout, 128x128, best validation mIoU).

Run folder: ``state.pt`` (everything ``--resume`` needs, written atomically at each epoch's
end and every ``checkpoint_every_s`` seconds inside an epoch, so that a killed run loses
minutes), ``best.pt`` (our checkpoint format, loadable by ``load_model``), ``log.jsonl``
(one line per epoch) and ``curves.png`` (losses and validation mIoU).

Under ``torchrun --nproc-per-node N`` the same command trains with DistributedDataParallel
(gloo on CPU, nccl on GPU); ``--batch-size`` stays the global batch.

Modules: settings.py (TrainSettings: one run), hardware.py (processes, device, bfloat16),
batches.py (datasets, the resumable sampler, loaders), run_state.py (state.pt), reporting.py
(log.jsonl, curves.png, file identities) and loop.py (the network, one step, train()).
"""
