"""tokenadapt's lab: what the benchmarks, examples, scripts and tests share, kept out of the library.

- `tokenadapt_lab.experiment`: the synthetic experiment harness (train variants, score them on
  ray-cast test sets) behind the demo and the paper tables;
- `tokenadapt_lab.sandbox_train`: how the sandbox depth model is trained;
- `tokenadapt_lab.tiny`: tiny random models (Depth Anything, DPT, timm ViTs) for tests and benchmarks.

Installed beside the library by ``make install`` (``pip install -e lab``); the library's wheel
does not contain it.
"""
