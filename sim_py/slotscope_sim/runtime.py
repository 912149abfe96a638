"""Process-wide settings that must be in place before the first `import sapien.render`."""

import os

# Mesa 25 (bookworm-backports) installs lvp_icd.json; older packages used an arch suffix.
LAVAPIPE_ICDS = ("/usr/share/vulkan/icd.d/lvp_icd.json", "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")


def lavapipe_icd():
    return next((p for p in LAVAPIPE_ICDS if os.path.exists(p)), None)


def configure() -> None:
    # SAPIEN binds the Vulkan ICD at import; on a GPU-less machine that must be lavapipe.
    icd = lavapipe_icd()
    if "VK_ICD_FILENAMES" not in os.environ and icd:
        os.environ["VK_ICD_FILENAMES"] = icd
    os.environ.setdefault("LP_NUM_THREADS", str(os.cpu_count() or 1))
    os.environ.setdefault("SAPIEN_DISABLE_RAY_TRACING", "1")
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    # ManiSkill's RecordEpisode asks GitPython for commit info; no git binary is needed.
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    _patch_render_device()


def _patch_render_device() -> None:
    """Let SAPIEN pick lavapipe when asked for the "cpu" device.

    ManiSkill builds ``RenderSystem(Device("cpu"))``; SAPIEN 3.0.3 scores a headless CPU
    device 0 for that hint and fails with 'Failed to find a supported physical device
    "cpu"', while ``RenderSystem()`` (best supported device) finds lavapipe. Images are
    still read back on the CPU because ManiSkill's render backend stays ``sapien_cpu``.
    """
    import sapien.render

    original = sapien.render.RenderSystem
    if getattr(original, "_slotscope_patched", False):
        return

    fell_back = []

    def render_system(*args, **kwargs):
        # SAPIEN renders on one device per process: once we fell back, stay there.
        if fell_back:
            return original()
        try:
            return original(*args, **kwargs)
        except RuntimeError as e:
            if "Failed to find a supported physical device" not in str(e) or not args:
                raise
            system = original()
            fell_back.append(True)
            return system

    render_system._slotscope_patched = True
    sapien.render.RenderSystem = render_system


def check_render_device() -> None:
    """Raise a RuntimeError naming the fix when no Vulkan device can render."""
    if lavapipe_icd() is None and "VK_ICD_FILENAMES" not in os.environ:
        raise RuntimeError(
            "no Vulkan CPU driver: install Mesa lavapipe with "
            "`apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` (or run scripts/setup.sh)"
        )
