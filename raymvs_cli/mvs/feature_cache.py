"""Per-image feature maps kept between depth predictions (a memo, not state that changes results).

A reconstruction predicts the depth of every view from the view and ~4 neighbours, so each image
passes through the 2D U-Net about five times. :class:`FeatureCache` keeps the U-Net's outputs of
recently seen images, keyed by a digest of the (padded) image itself, so a neighbour's features
are computed once. The depth maps stay a function of their inputs only: an entry is reused only
for the same pixels, model and precision; a different image is a miss; and every image's features
are computed alone (a batch of one: :func:`extract_per_view`), so they do not depend on which
other images happened to be missing in the same call. (A convolution over a batch of five gives
features up to ~5e-7 off those of the same image alone, enough to move a few fused points
between a straight run and one resumed from cached depth maps.)

Memory is bounded by ``max_bytes`` (least recently used entries go first): at 640x512 one view's
features take ~12 MB in float32, so the default 512 MiB holds ~40 views (a 1600x1200 view: ~75 MB).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import torch


def extract_per_view(model: torch.nn.Module, images: torch.Tensor) -> dict[str, torch.Tensor]:
    """``model.extract_features`` of images (B, V, 3, H, W), each image on its own: the same
    values whatever the batch (as in the cache)."""
    B, V = images.shape[:2]
    parts = [
        model.extract_features(images[b : b + 1, v : v + 1]) for b in range(B) for v in range(V)
    ]
    return {
        name: torch.cat([p[name] for p in parts]).reshape(B, V, *parts[0][name].shape[2:])
        for name in parts[0]
    }


class FeatureCache:
    """LRU memo of ``extract_features`` per image (see the module docstring)."""

    def __init__(self, max_bytes: int = 512 * 2**20):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple, dict[str, torch.Tensor]] = OrderedDict()
        self._bytes = 0
        self.hits = 0
        self.misses = 0

    @staticmethod
    def digest(image: torch.Tensor) -> str:
        """Digest of an image's pixels (a CPU tensor is hashed in place; a GPU one is copied to
        the host first, so callers holding the host copy pass its digest instead)."""
        pixels = image.detach().contiguous().cpu().numpy()
        return hashlib.blake2b(pixels.data, digest_size=16).hexdigest()  # no copy on the CPU

    @classmethod
    def _key(cls, model: torch.nn.Module, image: torch.Tensor, digest: str | None = None) -> tuple:
        digest = cls.digest(image) if digest is None else digest
        autocast = torch.is_autocast_enabled(image.device.type)
        return (
            id(model),
            str(image.device),
            tuple(image.shape),
            str(image.dtype),
            autocast,
            digest,
        )

    def features(
        self, model: torch.nn.Module, images: torch.Tensor, digests: list[str] | None = None
    ) -> dict[str, torch.Tensor]:
        """``model.extract_features(images)`` for images (1, V, 3, H, W), computing only the
        views not cached. ``digests``: optional per-view identities of the pixels (e.g.
        :meth:`digest` of the host copy of each image before padding; on a GPU this saves
        copying every image back to the host). Returns the same dict: each value
        (1, V, C, h, w)."""
        if images.shape[0] != 1:
            return extract_per_view(model, images)  # batches are not cached
        V = images.shape[1]
        if digests is not None and len(digests) != V:
            raise ValueError(f"FeatureCache.features: {len(digests)} digests for {V} views")
        keys = [
            self._key(model, images[0, v], None if digests is None else "in:" + digests[v])
            for v in range(V)
        ]
        missing = [v for v, k in enumerate(keys) if k not in self._items]
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        for v in missing:
            new = model.extract_features(images[:, v : v + 1])
            self._put(keys[v], {name: t[0, 0].clone() for name, t in new.items()})
        for k in keys:
            self._items.move_to_end(k)
        entries = [self._items[k] for k in keys]
        out = {name: torch.stack([e[name] for e in entries])[None] for name in entries[0]}
        self._evict()
        return out

    def _put(self, key: tuple, entry: dict[str, torch.Tensor]) -> None:
        self._items[key] = entry
        self._bytes += sum(t.numel() * t.element_size() for t in entry.values())

    def _evict(self) -> None:
        while self._bytes > self.max_bytes and len(self._items) > 1:
            _, entry = self._items.popitem(last=False)
            self._bytes -= sum(t.numel() * t.element_size() for t in entry.values())

    def clear(self) -> None:
        self._items.clear()
        self._bytes = 0
