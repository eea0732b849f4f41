"""moenerf: boost a fast grid NeRF with a mixture of experts.

The core package. It knows nothing of MLflow, Hydra or the service; the layers
above it (``pipelines``, ``service``) import it, never the other way round.

Floors, bottom up:

* ``cameras``            pinhole rays through pixel centres (OpenGL camera axes)
* ``data``               images (OpenImageIO), the Blender-format loader/writer, the scene simulator
* ``render``             samples along rays, packed volume rendering (Eq. 1)
* ``fields``             the field interface and the expert families
* ``moe``                density filter, gate, router, aux losses, the mixture field
* ``metrics``            PSNR/SSIM/LPIPS, FLOPs and non-zero parameters
* ``train``/``evaluate`` the optimisation loop and the auditable results file
"""

__version__ = "0.1.0"
