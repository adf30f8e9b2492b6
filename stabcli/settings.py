"""The command line's settings as a config: what ``stabilize --smoother X --crop Y ...`` runs with.

Here and not in the CLI, so benchmarks and scripts build exactly the
configuration a command line would, without Click.
"""

from __future__ import annotations

from .config import Border, FeatureConfig, MotionConfig, MotionModel, RenderConfig, SmoothingConfig, StabilizerConfig
from .errors import SettingError
from .smoothing import is_offline


class OptionError(SettingError):
    """A combination of options that cannot work; ``option`` names the one to change."""

    def __init__(self, option: str, message: str):
        super().__init__(message)
        self.option = option


#: Smoothers whose default crop is the automatic one (they run in two passes anyway).
AUTO_CROP_DEFAULT = ("l1",)


def build_config(smoother: str = SmoothingConfig.method, smoothing: float = SmoothingConfig.time_constant_s,
                 lag: int = SmoothingConfig.lag_frames, motion: str = "similarity", crop: float | str | None = None,
                 border: str = "replicate", analysis_width: int = FeatureConfig.analysis_width,
                 max_zoom: float | None = None, delay: int = 0, ignore: tuple = (),
                 auto_ignore: bool = True) -> StabilizerConfig:
    """The config ``stabilize`` runs with for its options (defaults: the command's own).

    ``crop`` is a percentage, ``"auto"`` or None (the smoother's default: a
    fixed 10 %, automatic for ``l1``). A combination that cannot work raises
    :class:`OptionError` naming the option; each stage's own checks raise
    ``ValueError`` when the config is built.
    """
    if crop is None:
        crop = "auto" if smoother in AUTO_CROP_DEFAULT else RenderConfig.crop_percent
    auto = crop == "auto"
    # auto: the crop percentage is the budget's default bound (--max-zoom raises it).
    percent = RenderConfig.crop_percent if auto else float(crop)
    render = RenderConfig(crop_percent=percent, border=Border(border))
    if max_zoom is not None and max_zoom < render.zoom and not auto:
        raise OptionError("--max-zoom", f"{max_zoom:g} is below the zoom of --crop {percent:g} ({render.zoom:.3f})")
    if auto and max_zoom is not None:
        # The bound of the automatic crop is --max-zoom itself, even when below the default crop's.
        if max_zoom > 2.0:
            raise OptionError("--max-zoom", f"{max_zoom:g}: with --crop auto the zoom is at most 2 (a 50 % crop)")
        percent = 100.0 * (1.0 - 1.0 / max_zoom)
        max_zoom = None
    if is_offline(smoother) and not auto:
        if percent <= 0:
            raise OptionError("--crop", f"the {smoother} smoother needs a crop budget: --crop above 0, or auto")
        if max_zoom is not None:
            raise OptionError("--max-zoom", f"with {smoother} the zoom is planned for the whole clip: use --crop auto "
                                     f"--max-zoom {max_zoom:g} (its bound) or a fixed --crop")
    return StabilizerConfig(
        features=FeatureConfig(analysis_width=analysis_width, ignore_px=ignore, auto_ignore=auto_ignore),
        motion=MotionConfig(model=MotionModel(motion)),
        smoothing=SmoothingConfig(method=smoother, time_constant_s=smoothing, lag_frames=lag, delay_frames=delay),
        render=RenderConfig(crop_percent=percent, border=Border(border), max_zoom=max_zoom, auto_crop=auto),
    )
