"""Weight-only mixed-bit quantization: variants as data, methods, packed artifacts, sizes.

Pure core: imports torch, numpy and safetensors only (never typer, rich, sqlmodel or mbq.db).
"""

from mbq.quant.apply import apply_variant, quantize_layers
from mbq.quant.artifact import ArtifactInfo, load_artifact, read_artifact_json, write_artifact
from mbq.quant.groups import GROUPS, group_of, quantizable_linears
from mbq.quant.info import aliases_of, variant_info
from mbq.quant.methods import METHODS, QuantizedWeight, dequantize, get_method, register_method
from mbq.quant.size import GroupSize, SizeReport, size_report
from mbq.quant.variants import (
    ResolvedVariant,
    describe_name,
    from_original_name,
    list_variant_names,
    parse_bitmap_text,
    resolve_variant,
)
from mbq.quant.w8a8 import W8A8Linear  # registers the `w8a8` method
from mbq.quant.awq import AWQ
from mbq.quant.gptq import GPTQ
from mbq.quant.hqq import HQQ
from mbq.quant.omniquant import OmniQuant
from mbq.quant.omse import OMSE
from mbq.quant.smoothquant import SmoothQuant

for _m in (GPTQ(), AWQ(), HQQ(), SmoothQuant(), OMSE(), OmniQuant()):
    register_method(_m)

__all__ = [
    "ArtifactInfo",
    "aliases_of",
    "load_artifact",
    "read_artifact_json",
    "variant_info",
    "write_artifact",
    "GROUPS",
    "METHODS",
    "GroupSize",
    "QuantizedWeight",
    "ResolvedVariant",
    "SizeReport",
    "W8A8Linear",
    "apply_variant",
    "dequantize",
    "describe_name",
    "from_original_name",
    "get_method",
    "group_of",
    "list_variant_names",
    "parse_bitmap_text",
    "quantizable_linears",
    "quantize_layers",
    "register_method",
    "resolve_variant",
    "size_report",
]
