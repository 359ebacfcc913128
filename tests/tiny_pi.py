"""Tiny pi0 / pi0.5 policies built in code: lerobot's real classes, small enough for CPU tests.

lerobot builds pi0's language model, action expert and SigLIP tower from fixed variants
(``get_gemma_config("gemma_2b")``, ``CONFIG_MAPPING["paligemma"]()`` with a 257k-token vocabulary and the
so400m vision tower): even with the Gemma widths shrunk a PI0Policy has 464 M parameters. Here the
Hugging Face configurations are built directly with small sizes, and subclasses of lerobot's
``PaliGemmaWithExpertModel``, ``PI0Pytorch`` / ``PI05Pytorch`` and ``PI0Policy`` / ``PI05Policy`` replace
only the constructors (the same statements as lerobot's, with these configurations). Every method that
runs (preprocessing, prefix embedding, the joint and the cached forward, ``save_pretrained``,
``from_pretrained``) is lerobot's own. Nothing is patched.

The tokenizer is a word-level ``tokenizers`` model over a fixed vocabulary, wrapped in transformers'
``PreTrainedTokenizerFast``: available offline, and lerobot's ``TokenizerProcessorStep`` takes it as is.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import nn
from transformers import GemmaConfig, PaliGemmaConfig, PreTrainedTokenizerFast, SiglipVisionConfig

WORDS = ("<pad>", "<eos>", "<bos>", "<unk>", "pick", "place", "the", "red", "blue", "cube", "in", "bowl", "up",
         "open", "drawer", "\n")
IMAGE_SIZE = 28
"""SigLIP patches of 14 pixels: 2 x 2 = 4 image tokens per camera."""
WIDTH, EXPERT_WIDTH, DEPTH, HEAD_DIM = 32, 16, 2, 4
"""lerobot's joint attention reshapes to 8 heads (``1 * 8 * head_dim``), so 8 heads of 4."""


def tokenizer() -> PreTrainedTokenizerFast:
    """A word-level tokenizer over ``WORDS`` (no download)."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(" ", behavior="removed")
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>",
                                   unk_token="<unk>")


def _hf_configs(adarms_expert: bool) -> tuple[PaliGemmaConfig, GemmaConfig]:
    text = dict(head_dim=HEAD_DIM, num_attention_heads=8, num_key_value_heads=1, num_hidden_layers=DEPTH,
                vocab_size=len(WORDS), hidden_activation="gelu_pytorch_tanh", dtype="float32")
    vision = SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                patch_size=14, image_size=IMAGE_SIZE, projection_dim=WIDTH, vision_use_head=False,
                                projector_hidden_act="gelu_fast", dtype="float32")
    language = GemmaConfig(hidden_size=WIDTH, intermediate_size=64, use_adarms=False, adarms_cond_dim=None, **text)
    vlm = PaliGemmaConfig(vision_config=vision, text_config=language, vocab_size=len(WORDS),
                          image_token_index=len(WORDS), projection_dim=WIDTH)
    expert = GemmaConfig(hidden_size=EXPERT_WIDTH, intermediate_size=32, use_adarms=adarms_expert,
                         adarms_cond_dim=EXPERT_WIDTH if adarms_expert else None, **text)
    return vlm, expert


class TinyPaliGemmaWithExpert(modeling_pi0.PaliGemmaWithExpertModel):
    """lerobot's PaliGemma + expert with small configurations (its constructor, these configs)."""

    def __init__(self, vlm: PaliGemmaConfig, expert: GemmaConfig, precision: torch.dtype) -> None:
        nn.Module.__init__(self)
        self.freeze_vision_encoder = False
        self.train_expert_only = False
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm)
        self.gemma_expert = PiGemmaForCausalLM(config=expert)
        self.gemma_expert.model.embed_tokens = None
        self.precision = precision
        self.to_bfloat16_for_selected_params(precision)
        self._set_requires_grad()


class TinyPaliGemmaWithExpert05(modeling_pi05.PaliGemmaWithExpertModel):
    """pi0.5's copy of the same module (it has its own joint attention)."""

    __init__ = TinyPaliGemmaWithExpert.__init__  # type: ignore[assignment]


class TinyPI0Pytorch(PI0Pytorch):
    def __init__(self, config: PI0Config, rtc_processor: Any = None) -> None:
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        vlm, expert = _hf_configs(adarms_expert=False)
        self.paligemma_with_expert = TinyPaliGemmaWithExpert(vlm, expert, config.dtype)
        self.action_in_proj = nn.Linear(config.max_action_dim, EXPERT_WIDTH)
        self.action_out_proj = nn.Linear(EXPERT_WIDTH, config.max_action_dim)
        self.state_proj = nn.Linear(config.max_state_dim, EXPERT_WIDTH)
        self.action_time_mlp_in = nn.Linear(2 * EXPERT_WIDTH, EXPERT_WIDTH)
        self.action_time_mlp_out = nn.Linear(EXPERT_WIDTH, EXPERT_WIDTH)
        self.gradient_checkpointing_enabled = False


class TinyPI05Pytorch(PI05Pytorch):
    def __init__(self, config: PI05Config, rtc_processor: Any = None) -> None:
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        vlm, expert = _hf_configs(adarms_expert=True)
        self.paligemma_with_expert = TinyPaliGemmaWithExpert05(vlm, expert, config.dtype)
        self.paligemma_with_expert.fp32_joint_attention = self.fp32_joint_attention
        self.action_in_proj = nn.Linear(config.max_action_dim, EXPERT_WIDTH)
        self.action_out_proj = nn.Linear(EXPERT_WIDTH, config.max_action_dim)
        self.time_mlp_in = nn.Linear(EXPERT_WIDTH, EXPERT_WIDTH)
        self.time_mlp_out = nn.Linear(EXPERT_WIDTH, EXPERT_WIDTH)
        self.proprio_history_proj = None
        self.gradient_checkpointing_enabled = False


class _TinyMixin:
    core: ClassVar[type[nn.Module]]

    def __init__(self, config: Any, **kwargs: Any) -> None:
        PreTrainedPolicy.__init__(self, config)  # type: ignore[arg-type]
        config.validate_features()
        self.config = config
        self.init_rtc_processor()  # type: ignore[attr-defined]
        self.model = self.core(config, rtc_processor=self.rtc_processor)  # type: ignore[attr-defined]
        self.model.to(config.device)
        self.reset()  # type: ignore[attr-defined]


class TinyPI0Policy(_TinyMixin, PI0Policy):
    core = TinyPI0Pytorch


class TinyPI05Policy(PI05Policy):
    model_class = TinyPI05Pytorch  # PI05Policy builds ``self.model_class``: no constructor to replace


CAMERAS = ("observation.images.top", "observation.images.wrist")


def features(state_dim: int, action_dim: int) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE)) for k in CAMERAS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}


def tiny_config(kind: str = "pi0", state_dim: int = 5, action_dim: int = 3, chunk_size: int = 6) -> Any:
    inputs, outputs = features(state_dim, action_dim)
    cls = {"pi0": PI0Config, "pi05": PI05Config}[kind]
    return cls(input_features=inputs, output_features=outputs, chunk_size=chunk_size, n_action_steps=chunk_size,
               max_state_dim=max(8, state_dim), max_action_dim=max(8, action_dim + 2),  # some padded dims
               image_resolution=(IMAGE_SIZE, IMAGE_SIZE), dtype=torch.float32, tokenizer_max_length=6, device="cpu")


def tiny_policy(kind: str = "pi0", seed: int = 0, **kwargs: Any) -> PI0Policy | PI05Policy:
    torch.manual_seed(seed)
    cls = {"pi0": TinyPI0Policy, "pi05": TinyPI05Policy}[kind]
    return cls(tiny_config(kind, **kwargs)).eval()
