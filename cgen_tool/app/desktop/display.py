"""Whether a window can open here, asked before Open3D tries: without an X display Open3D
silently runs "headless" and never draws, and without a Vulkan driver it aborts the process.
"""

from __future__ import annotations

import ctypes
import os
import socket

VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO = 1
HEADLESS_HINT = ("run headless work with 'cgen-tool generate' or 'cgen-tool batch' instead, or start the app on "
                 "a display (e.g. xvfb-run cgen-tool app)")


class _InstanceCreateInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_uint32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]


def x_display_problem(display: str | None) -> str | None:
    """Why the X display ``display`` (``:N``, ``host:N``, ``:N.S``) cannot be reached, or None."""
    if not display:
        return "no display (DISPLAY is not set)"
    host, _, rest = display.rpartition(":")
    try:
        number = int(rest.split(".")[0])
    except ValueError:
        return f"DISPLAY={display!r} is not an X display name"
    try:
        if host in ("", "unix"):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.settimeout(2.0)
                sock.connect(f"/tmp/.X11-unix/X{number}")
        else:
            socket.create_connection((host, 6000 + number), timeout=2.0).close()
    except OSError as exc:
        return f"the X display {display} does not answer ({exc.strerror or exc})"
    return None


def vulkan_problem() -> str | None:
    """Why Vulkan cannot draw here (no loader, no driver), or None: Open3D's window needs it."""
    try:
        vulkan = ctypes.CDLL("libvulkan.so.1")
    except OSError:
        return "no Vulkan loader (install libvulkan1 and a driver, e.g. Mesa's mesa-vulkan-drivers)"
    info = _InstanceCreateInfo(sType=VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO)
    instance = ctypes.c_void_p()
    if vulkan.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(instance)) != 0:
        return "no Vulkan driver answers (install one, e.g. Mesa's mesa-vulkan-drivers)"
    try:
        count = ctypes.c_uint32(0)
        vulkan.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), None)
        if count.value == 0:
            return "Vulkan finds no device (install a driver, e.g. Mesa's mesa-vulkan-drivers)"
    finally:
        vulkan.vkDestroyInstance(instance, None)
    return None


def display_problem() -> str | None:
    """Why the app's window cannot open on this machine, or None when it can."""
    return x_display_problem(os.environ.get("DISPLAY")) or vulkan_problem()
