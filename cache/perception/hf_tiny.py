"""Tiny randomly initialised BLIP / Grounding-DINO / SAM / ViT / CLIP models saved to a folder.

Weights cannot be downloaded here, so the ``hf`` backend is tested end to end on these: real
configs, real processors, saved with ``save_pretrained`` and loaded back through the same
``from_pretrained`` code a user with the real weights runs. Their outputs are noise. The configs
follow ``../shared/ENV-NOTES.md`` (SAM's ``num_pos_feats`` is half the prompt encoder's hidden
size; Grounding-DINO needs two decoder layers).
"""

from __future__ import annotations

from pathlib import Path

WORDS = ("the floor ground carpet door frame a an of with and room view wall ceiling next to "
         "chair stool bed table lamp picture sofa plant rug window mirror").split()


def tiny_vocab(extra: tuple[str, ...] = ()) -> dict[str, int]:
    toks = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", ","]
    for w in list(WORDS) + [w for e in extra for w in e.lower().split()]:
        if w not in toks:
            toks.append(w)
    return {t: i for i, t in enumerate(toks)}


def build_tiny_models(out: Path | str, seed: int = 0, extra_words: tuple[str, ...] = ()
                      ) -> dict[str, Path]:
    """Write ``captioner``, ``detector`` and ``segmenter`` folders under ``out``; returns their
    paths by role."""
    import torch
    from transformers import (
        BertConfig,
        BertTokenizer,
        BlipConfig,
        BlipForConditionalGeneration,
        BlipImageProcessorPil,
        BlipProcessor,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
        SamConfig,
        SamImageProcessorPil,
        SamModel,
        SamProcessor,
        SwinConfig,
    )

    out = Path(out)
    vocab = tiny_vocab(extra_words)
    tok = BertTokenizer(vocab=vocab, do_lower_case=True)
    torch.manual_seed(seed)
    paths = {"captioner": out / "blip", "detector": out / "grounding-dino", "segmenter": out / "sam"}

    swin_kw: dict = {"out_features": ["stage2", "stage3", "stage4"]}
    swin = SwinConfig(image_size=224, embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                      window_size=7, **swin_kw)
    bert = BertConfig(vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1,
                      num_attention_heads=2, intermediate_size=64, max_position_embeddings=64)
    gcfg = GroundingDinoConfig(backbone_config=swin, text_config=bert, d_model=32,
                               encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32,
                               decoder_ffn_dim=32, encoder_attention_heads=2,
                               decoder_attention_heads=2, num_queries=6, num_feature_levels=4,
                               encoder_n_points=2, decoder_n_points=2, max_text_len=32)
    GroundingDinoForObjectDetection(gcfg).save_pretrained(paths["detector"])
    GroundingDinoProcessor(image_processor=GroundingDinoImageProcessorPil(
        size={"shortest_edge": 64, "longest_edge": 96}), tokenizer=tok).save_pretrained(
        paths["detector"])

    bcfg = BlipConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, num_hidden_layers=2,
                         num_attention_heads=2, intermediate_size=64, max_position_embeddings=64,
                         encoder_hidden_size=32, bos_token_id=vocab["[CLS]"],
                         sep_token_id=vocab["[SEP]"], pad_token_id=vocab["[PAD]"]),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                           num_attention_heads=2, image_size=32, patch_size=8),
        projection_dim=32)
    BlipForConditionalGeneration(bcfg).save_pretrained(paths["captioner"])
    BlipProcessor(image_processor=BlipImageProcessorPil(size={"height": 32, "width": 32}),
                  tokenizer=tok).save_pretrained(paths["captioner"])

    scfg = SamConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                           num_attention_heads=2, image_size=64, patch_size=8, output_channels=32,
                           window_size=4, global_attn_indexes=[1], mlp_dim=64, num_pos_feats=16),
        prompt_encoder_config=dict(hidden_size=32, image_size=64, patch_size=8,
                                   mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=32, mlp_dim=64, num_hidden_layers=2,
                                 num_attention_heads=2, iou_head_hidden_dim=32))
    SamModel(scfg).save_pretrained(paths["segmenter"])
    SamProcessor(image_processor=SamImageProcessorPil(
        size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})).save_pretrained(
        paths["segmenter"])
    return paths


def build_tiny_feature_models(out: Path | str, seed: int = 0, hidden: int = 48,
                              projection: int = 24) -> dict[str, Path]:
    """Write a tiny ViT (``vit``: ``ViTModel``, [CLS] width ``hidden``) and a tiny CLIP vision
    tower with its projection (``clip``: ``CLIPVisionModelWithProjection``, width
    ``projection``), each with its PIL image processor, under ``out``: the ``--feature-model``
    of the hf backend. Returns their paths by family."""
    import torch
    from transformers import (
        CLIPImageProcessorPil,
        CLIPVisionConfig,
        CLIPVisionModelWithProjection,
        ViTConfig,
        ViTImageProcessorPil,
        ViTModel,
    )

    out = Path(out)
    paths = {"vit": out / "vit", "clip": out / "clip"}
    torch.manual_seed(seed)
    vit = ViTConfig(image_size=32, patch_size=8, hidden_size=hidden, num_hidden_layers=2,
                    num_attention_heads=2, intermediate_size=2 * hidden)
    ViTModel(vit, add_pooling_layer=False).save_pretrained(paths["vit"])
    ViTImageProcessorPil(size={"height": 32, "width": 32}).save_pretrained(paths["vit"])
    clip = CLIPVisionConfig(image_size=32, patch_size=8, hidden_size=hidden,
                            num_hidden_layers=2, num_attention_heads=2,
                            intermediate_size=2 * hidden, projection_dim=projection)
    CLIPVisionModelWithProjection(clip).save_pretrained(paths["clip"])
    CLIPImageProcessorPil(size={"shortest_edge": 32},
                          crop_size={"height": 32, "width": 32}).save_pretrained(paths["clip"])
    return paths
