"""Decoder adapters: a small per-camera change to a depth model's decoder, owned by a token set.

A token set may carry one decoder adapter. It acts on the decoder's *stages*: the modules a
`DepthAdapter` names in `decoder_stages()` (DPT / Depth Anything: the reassemble layers, the
projection convolutions, the fusion layers and the head's convolutions; your own model:
``GenericAdapter(decoder=...)``), indexed by their position in that list, never by module path.

- ``affine``: a per-channel scale and shift on each stage's output ``(B, C, ...)``, identity at
  init (scale 1, shift 0): ``2 * sum(C)`` parameters. Stored as one ``(2, sum(C))`` tensor
  (row 0 the scales, row 1 the shifts, stage after stage). Mixed-camera batches work: each
  sample gets its own set's scale and shift (ones and zeros for samples without one).
- ``lora``: LoRA (PEFT, ``pip install 'tokenadapt[peft]'``) on every ``Conv2d`` and ``Linear``
  inside the stages (not ``ConvTranspose2d``: PEFT has no LoRA for it), one PEFT adapter per set
  name, ``B = 0`` at init. PEFT switches adapters per module, not per sample, so a mixed batch
  that involves a lora set is refused. While a lora set is attached, PEFT's layers wrap the
  target modules (the model's state-dict keys gain ``base_layer`` / ``lora_*``, as with PEFT);
  `DecoderAdapters.remove` (and deleting the last lora set) puts the original modules back.

Stage outputs are modulated by replacing the stage's instance ``forward`` with a small callable
object, for the reasons `tokenadapt.patch` gives (deepcopy and pickle keep working, module paths
do not move); with no affine set selected the stage returns its output untouched, so the model
is bit-exact.
"""

from .adapters import DecoderAdapters, Selection, StageForward
from .config import DECODER_KINDS, DecoderConfig, DecoderKind, decoder_shapes, lora_targets, stage_channels

__all__ = [
    "DECODER_KINDS",
    "DecoderAdapters",
    "DecoderConfig",
    "DecoderKind",
    "Selection",
    "StageForward",
    "decoder_shapes",
    "lora_targets",
    "stage_channels",
]
