"""The tiny preset's tokenizer, built in code: UTF-8 bytes plus four special tokens.

Real-scale presets use the checkpoint's own tokenizer from its local folder instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ByteTokenizer:
    """ids 0..255 are bytes; then pad, vision start, vision end, the image placeholder and a video id."""

    max_length: int = 48

    pad_id: int = 256
    vision_start_id: int = 257
    vision_end_id: int = 258
    image_id: int = 259
    video_id: int = 260  # reserved: Qwen3-VL needs a video token id distinct from the image one
    vocab_size: int = 261

    def encode(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(ids (B, max_length) int64, mask (B, max_length) bool); longer texts are cut at max_length."""
        ids = np.full((len(texts), self.max_length), self.pad_id, dtype=np.int64)
        mask = np.zeros((len(texts), self.max_length), dtype=bool)
        for i, text in enumerate(texts):
            b = list(text.encode("utf-8"))[: self.max_length]
            ids[i, : len(b)] = b
            mask[i, : len(b)] = True
        return ids, mask

    def decode(self, ids: np.ndarray) -> str:
        return bytes(int(i) for i in ids if int(i) < 256).decode("utf-8", errors="replace")
