"""The evaluation report: metrics per variant, over the image and by angle from the optical axis.

>>> row = {"abs_rel": 0.1, "rmse": 1.0, "delta1": 0.9, "delta2": 1.0, "delta3": 1.0, "images": 2,
...        "bins": {"0-30": {"abs_rel": 0.05, "rmse": 0.5, "delta1": 1.0, "delta2": 1.0, "delta3": 1.0,
...                          "images": 2, "valid_pixels": 40}}}
>>> print(EvalReport({"base": {"mean": row, "images": []}}, {"depth": "raydist"}).to_markdown().splitlines()[4])
| base | 0.1000 | 1.0000 | 0.9000 | 1.0000 | 1.0000 | 2 |
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tokenadapt.recipe.metrics import METRIC_NAMES

__all__ = ["EvalReport"]

_BINNED = (("abs_rel", "AbsRel ↓"), ("rmse", "RMSE ↓"), ("delta1", "δ1 ↑"))


@dataclass
class EvalReport:
    """Metrics per variant: ``variants[name] = {"mean": {...}, "images": [{"stem", ...}, ...]}``.

    ``mean`` is :func:`~tokenadapt.recipe.score.mean_scores` of the images (with ``"bins"``, and
    ``"legacy"``, the old protocol's means, when asked for); ``settings`` holds the resolved protocol.
    """

    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"settings": self.settings, "variants": self.variants}

    def to_markdown(self) -> str:
        """The whole-image table (one row per variant), then one table per metric by angle bin."""
        legacy = any(r["mean"].get("legacy") for r in self.variants.values())
        header = "| variant | AbsRel ↓ | RMSE ↓ | δ1 ↑ | δ2 ↑ | δ3 ↑ | images |"
        if legacy:
            header += " legacy z-disparity AbsRel ↓ | legacy δ1 ↑ |"
        lines = [self._caption(), "", header, "|" + "---|" * header.count(" |")]
        for name, result in self.variants.items():
            mean = result["mean"]
            cells = [f"{mean[m]:.4f}" for m in METRIC_NAMES] + [str(mean["images"])]
            if legacy:
                old = mean.get("legacy") or {}
                cells += [f"{old[m]:.4f}" if m in old else "n/a" for m in ("abs_rel", "delta1")]
            if "uncovered" in mean:
                name = f"{name} ({100 * mean['uncovered']:.1f}% uncovered)"
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += self._bin_tables()
        return "\n".join(lines) + "\n"

    def _caption(self) -> str:
        s = self.settings
        text = (f"Depth compared: {s.get('depth', '?')} (ground truth stored as {s.get('depth_kind', '?')}); "
                f"alignment: {s.get('alignment', '?')}, fitted per image in inverse depth; protocol: "
                f"{s.get('protocol', 'sound')}. Means over images, each image weighing one.")
        if s.get("undefined_pixels"):
            text += f" {s['undefined_pixels']} ground-truth pixels left out where the compared depth is undefined."
        return text

    def _bin_tables(self) -> list[str]:
        labels: list[str] = []
        for result in self.variants.values():
            for label in result["mean"].get("bins", {}):
                if label not in labels:
                    labels.append(label)
        if not labels:
            return []
        lines: list[str] = []
        first_name, first = next(iter(self.variants.items()))
        first_bins = first["mean"].get("bins", {})
        total = sum(first_bins[b]["valid_pixels"] for b in first_bins) or 1
        for key, title in _BINNED:
            lines += ["", f"{title} by angle from the optical axis (degrees; images with pixels in the bin)", "",
                      "| variant | " + " | ".join(f"{label}°" for label in labels) + " |",
                      "|" + "---|" * (len(labels) + 1)]
            for name, result in self.variants.items():
                bins = result["mean"].get("bins", {})
                cells = [f"{bins[b][key]:.4f} ({bins[b]['images']})" if b in bins and bins[b]["images"] else "n/a"
                         for b in labels]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            if key == "abs_rel":
                lines.append(f"| pixels scored ({first_name}) | " + " | ".join(
                    f"{first_bins[b]['valid_pixels']} ({100 * first_bins[b]['valid_pixels'] / total:.1f}%)"
                    if b in first_bins else "n/a" for b in labels) + " |")
        return lines
