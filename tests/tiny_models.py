"""Builders of tiny, randomly initialised zero-shot detectors saved like real checkpoints.

Each ``build_tiny_*(path)`` writes a complete transformers checkpoint (config, safetensors weights,
tokenizer and image processor) to ``path`` and returns it, so ``TransformersDetector(model=path)``
runs the real loading, batching and post-processing code on CPU in milliseconds. Weights are
random (seeded, so the same call builds the same model): the boxes mean nothing, but their
shapes, coordinates and bookkeeping are real. Usable from tests and benchmarks alike; needs
transformers (the ``hf`` extra), never torchvision or timm, and never touches the network.

The tokenizers are built in memory from hand-made vocabularies: a character-level CLIP BPE for
OWL (its pooling takes the highest token id, so ``<|endoftext|>`` is last, and OWL treats a
query whose first id is 0 as padding, so id 0 is the pad token ``!``), and a BERT WordPiece for
Grounding DINO whose ids 101, 102, 1012 and 1029 are ``[CLS]``, ``[SEP]``, ``.`` and ``?``, the
ids the model hard-codes as phrase delimiters.
"""

from __future__ import annotations

import string
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

WORDS = ("a", "an", "the", "of", "red", "blue", "green", "cup", "can", "mug", "bottle", "box",
         "banana", "apple", "bowl", "spoon", "plate", "toy", "block", "robot")
"""Whole words in the tiny BERT vocabulary; any other word is spelt in ``##`` letter pieces."""


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Seed torch for one model build, restoring the caller's RNG state (and quiet the bars)."""
    import torch
    from transformers.utils import logging

    bars = logging.is_progress_bar_enabled()
    logging.disable_progress_bar()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        if bars:
            logging.enable_progress_bar()


def _clip_tokenizer():
    from transformers import CLIPTokenizer

    symbols = string.ascii_lowercase + string.digits + ".,'-"
    vocab = {"!": 0}
    for suffix in ("", "</w>"):
        for char in symbols:
            vocab[char + suffix] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], pad_token="!", model_max_length=16)


def _bert_tokenizer(max_length: int):
    from transformers import BertTokenizer

    special = {0: "[PAD]", 100: "[UNK]", 101: "[CLS]", 102: "[SEP]", 103: "[MASK]",
               1012: ".", 1029: "?"}
    pieces = [*string.ascii_lowercase, *(f"##{c}" for c in string.ascii_lowercase),
              *string.digits, ",", "'", "-", *WORDS]
    pieces = [p for p in dict.fromkeys(pieces)]
    tokens: list[str] = []
    free = iter(pieces)
    for i in range(1030):
        tokens.append(special.get(i) or (next(free, None) if i > 103 else None) or f"[unused{i}]")
    vocab = {token: i for i, token in enumerate(tokens)}
    return BertTokenizer(vocab=vocab, model_max_length=max_length)


def _grid_boxes(model):
    """Zero an OWL box head's last layer, so each box is its patch's cell of the input grid.

    A random head saturates the sigmoid into zero-area boxes that clipping drops; the grid boxes
    are known in advance (cell ``(r, c)`` of a ``g x g`` grid has centre ``((c+1)/g, (r+1)/g)``
    and size ``1/g``, transformers' ``compute_box_bias``) while scores stay random.
    """
    import torch

    with torch.no_grad():
        model.box_head.dense2.weight.zero_()
        model.box_head.dense2.bias.zero_()
    return model


def _to_pickle(path: Path) -> None:
    """Turn a saved checkpoint into a legacy one: ``pytorch_model.bin`` and no safetensors.

    transformers 5 always saves safetensors (``safe_serialization`` is gone), so a pickled
    checkpoint, which ovla-data refuses to load, is made by hand.
    """
    import torch
    from safetensors.torch import load_file

    weights = path / "model.safetensors"
    torch.save(load_file(weights), path / "pytorch_model.bin")
    weights.unlink()


def _owl_text_config(vocab_size: int) -> dict:
    return dict(vocab_size=vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                num_attention_heads=2, max_position_embeddings=16, pad_token_id=0,
                bos_token_id=vocab_size - 2, eos_token_id=vocab_size - 1)


def _owl_vision_config(image_size: int, patch_size: int) -> dict:
    return dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                image_size=image_size, patch_size=patch_size)


def build_tiny_owlv2(path: str | Path, *, image_size: int = 64, patch_size: int = 16,
                     safe_serialization: bool = True, seed: int = 0) -> Path:
    """A tiny OWLv2 (1-layer 32-wide towers, 64 px input, 16 boxes) saved to ``path``.

    ``safe_serialization=False`` leaves a legacy ``pytorch_model.bin`` instead of safetensors.
    """
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2Processor
    from transformers.models.owlv2.image_processing_pil_owlv2 import Owlv2ImageProcessorPil

    path = Path(path)
    tokenizer = _clip_tokenizer()
    config = Owlv2Config(text_config=_owl_text_config(len(tokenizer)),
                         vision_config=_owl_vision_config(image_size, patch_size),
                         projection_dim=32)
    image_processor = Owlv2ImageProcessorPil(size={"height": image_size, "width": image_size})
    with _seeded(seed):
        _grid_boxes(Owlv2ForObjectDetection(config)).save_pretrained(path)
    Owlv2Processor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    if not safe_serialization:
        _to_pickle(path)
    return path


def build_tiny_owlvit(path: str | Path, *, image_size: int = 64, patch_size: int = 16,
                      seed: int = 0) -> Path:
    """A tiny OWL-ViT (same sizes as ``build_tiny_owlv2``) saved to ``path``."""
    from transformers import OwlViTConfig, OwlViTForObjectDetection, OwlViTProcessor
    from transformers.models.owlvit.image_processing_pil_owlvit import OwlViTImageProcessorPil

    path = Path(path)
    tokenizer = _clip_tokenizer()
    config = OwlViTConfig(text_config=_owl_text_config(len(tokenizer)),
                          vision_config=_owl_vision_config(image_size, patch_size),
                          projection_dim=32)
    size = {"height": image_size, "width": image_size}
    image_processor = OwlViTImageProcessorPil(size=size, crop_size=size)
    with _seeded(seed):
        _grid_boxes(OwlViTForObjectDetection(config)).save_pretrained(path)
    OwlViTProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


def build_tiny_grounding_dino(path: str | Path, *, model_type: str = "grounding-dino",
                              max_text_len: int = 32, seed: int = 0) -> Path:
    """A tiny Grounding DINO (or ``model_type="mm-grounding-dino"``, LLMDet's) saved to ``path``.

    Swin backbone (embed_dim 8, one block per stage), 1-layer BERT text tower of width 16,
    d_model 32, 1 encoder and 2 decoder layers, 30 queries, ``max_text_len`` prompt tokens; the
    image processor resizes to a 64 px shortest / 96 px longest edge.
    """
    from transformers import BertConfig, GroundingDinoProcessor, SwinConfig
    from transformers.models.grounding_dino.image_processing_pil_grounding_dino import (
        GroundingDinoImageProcessorPil,
    )

    if model_type == "grounding-dino":
        from transformers import GroundingDinoConfig as Config
        from transformers import GroundingDinoForObjectDetection as Model
    elif model_type == "mm-grounding-dino":
        from transformers import MMGroundingDinoConfig as Config
        from transformers import MMGroundingDinoForObjectDetection as Model
    else:
        raise ValueError(f"model_type must be grounding-dino or mm-grounding-dino, got "
                         f"{model_type!r}")
    path = Path(path)
    tokenizer = _bert_tokenizer(max_text_len)
    backbone = SwinConfig(image_size=64, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1],
                          num_heads=[1, 1, 1, 1], window_size=2, out_indices=[2, 3, 4])
    text = BertConfig(vocab_size=len(tokenizer), hidden_size=16, num_hidden_layers=1,
                      num_attention_heads=2, intermediate_size=32,
                      max_position_embeddings=max_text_len)
    config = Config(backbone_config=backbone, text_config=text, d_model=32, encoder_layers=1,
                    decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32,
                    encoder_attention_heads=2, decoder_attention_heads=2, num_queries=30,
                    encoder_n_points=1, decoder_n_points=1, max_text_len=max_text_len)
    image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 64,
                                                           "longest_edge": 96})
    with _seeded(seed):
        Model(config).save_pretrained(path)
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(
        path)
    return path


def build_tiny_bert(path: str | Path, *, seed: int = 0) -> Path:
    """A tiny BERT encoder saved to ``path``: a real checkpoint that is no detector."""
    from transformers import BertConfig, BertModel

    path = Path(path)
    tokenizer = _bert_tokenizer(32)
    config = BertConfig(vocab_size=len(tokenizer), hidden_size=16, num_hidden_layers=1,
                        num_attention_heads=2, intermediate_size=32, max_position_embeddings=32)
    with _seeded(seed):
        BertModel(config).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path
