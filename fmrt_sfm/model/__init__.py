"""The FMRT network, one module per block of the paper."""
from .awpe import AWPE, MLPPE, SinusoidalPE
from .backbone import ResNetFPN_8_2, XFeatFPN
from .cmb import CMB, chunked_coarse_matches, dual_softmax, mutual_nn_matches
from .fmb import FMB
from .fmrt import FMRT
from .recformer import FPL, GPAL, LPFFN, PWL, RecFormer, RecFormerStack

__all__ = ["AWPE", "MLPPE", "SinusoidalPE", "ResNetFPN_8_2", "XFeatFPN", "CMB", "chunked_coarse_matches",
           "dual_softmax", "mutual_nn_matches", "FMB", "FMRT", "FPL", "GPAL", "LPFFN", "PWL", "RecFormer",
           "RecFormerStack"]
