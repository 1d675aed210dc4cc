"""Video evaluation: metrics (PSNR, SSIM, LPIPS, FVD, flow EPE) with confidence intervals, and report.html.

Import-light: the submodules load torch/torchvision/scipy when used. Its settings are the run
config's ``eval:`` section (:class:`cogrobot.config.EvalConfig`).
"""
