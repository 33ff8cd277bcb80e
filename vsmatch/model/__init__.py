"""VSFormer (AAAI 2024), one module per paper component.

``VSFormer(config=None)`` builds the network; ``load(path_or_"default")`` returns it with weights
in eval mode.  See :class:`vsmatch.model.vsformer.VSFormer` for the input/output contract.

    blocks.py    ResBlock, PointCN, TransformerLayer, attention kernels, BN folding
    visual.py    VCExtractor (ResNet-34 stem + layer1, cross-attention, MLP)
    fusion.py    VSFusion / VSFusionLight
    context.py   ContextFormer: kNN graph, graph attention block, annular conv,
                 length-similarity attention, pruning, inlier predictor
    vsformer.py  the whole network, its config
    official.py  official checkpoints: key map, reading, conversion
    loading.py   ``load``: vsmatch safetensors files and official checkpoints
"""
from .loading import DEFAULT_WEIGHTS, load
from .vsformer import INJECT_KEYS, MIN_POINTS, VSFormer, VSFormerConfig, with_side_inputs

__all__ = ["VSFormer", "VSFormerConfig", "load", "with_side_inputs", "DEFAULT_WEIGHTS", "INJECT_KEYS",
           "MIN_POINTS"]
