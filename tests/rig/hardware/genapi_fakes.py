"""A small stand-in for a GenApi node map and for harvesters, for the camera backend tests."""

from __future__ import annotations

import numpy as np

RW, NA = 4, 1  # genicam EAccessMode values: read/write, not available


class Entry:
    def __init__(self, symbolic, mode=RW):
        self.symbolic, self._mode = symbolic, mode

    def get_access_mode(self):
        return self._mode


class Node:
    def __init__(self, value=None, entries=None, lo=None, hi=None, mode=RW, on_execute=None):
        self.value = value
        self.entries = [Entry(e) if isinstance(e, str) else e for e in (entries or [])]
        self.symbolics = [e.symbolic for e in self.entries]
        self.min, self.max = lo, hi
        self._mode = mode
        self._on_execute = on_execute
        self.history = []

    def get_access_mode(self):
        return self._mode

    def execute(self):
        self._on_execute()

    def __setattr__(self, name, value):
        if name == "value" and "history" in self.__dict__:
            if self.entries and value not in self.symbolics:
                raise ValueError(f"{value} not an entry")
            self.history.append(value)
        super().__setattr__(name, value)


class NodeMap:
    """genicam.genapi.NodeMap's has_node/get_node, over a dict of :class:`Node`; TriggerMode is per selector."""

    def __init__(self, nodes: dict[str, Node]):
        self.nodes = nodes
        self.trigger_modes = {}

    def has_node(self, name):
        return name in self.nodes

    def get_node(self, name):
        if name == "TriggerMode" and "TriggerSelector" in self.nodes:
            return _SelectedTriggerMode(self)
        return self.nodes[name]


class _SelectedTriggerMode(Node):
    def __init__(self, nm):
        object.__setattr__(self, "_nm", nm)
        base = nm.nodes["TriggerMode"]
        object.__setattr__(self, "entries", base.entries)
        object.__setattr__(self, "symbolics", base.symbolics)
        object.__setattr__(self, "_mode", RW)

    @property
    def value(self):
        return self._nm.trigger_modes.get(self._nm.nodes["TriggerSelector"].value, "Off")

    @value.setter
    def value(self, v):
        if v not in self.symbolics:
            raise ValueError(v)
        self._nm.trigger_modes[self._nm.nodes["TriggerSelector"].value] = v


def sfnc_nodemap(**overrides) -> NodeMap:
    """The features a typical USB3 Vision camera offers."""
    nodes = {
        "Width": Node(640), "Height": Node(480),
        "PixelFormat": Node("Mono12", ["Mono8", "Mono10", "Mono12", "BayerRG8"]),
        "AcquisitionMode": Node("SingleFrame", ["SingleFrame", "Continuous"]),
        "TriggerSelector": Node("FrameStart", ["FrameBurstStart", "FrameStart"]),
        "TriggerMode": Node("Off", ["Off", "On"]),
        "TriggerSource": Node("Software", ["Software", "Line1", "Line3", Entry("Line2", NA)]),
        "TriggerActivation": Node("RisingEdge", ["RisingEdge", "FallingEdge"]),
        "ExposureAuto": Node("Continuous", ["Off", "Once", "Continuous"]),
        "ExposureMode": Node("Timed", ["Timed", "TriggerWidth"]),
        "ExposureTime": Node(10000.0, lo=20.0, hi=1e6),
        "GainAuto": Node("Continuous", ["Off", "Continuous"]),
        "Gain": Node(0.0, lo=0.0, hi=24.0),
        "AcquisitionFrameRateEnable": Node(False),
        "AcquisitionFrameRate": Node(30.0, lo=1.0, hi=200.0),
        "TriggerSoftware": Node(None),
    }
    nodes.update(overrides)
    return NodeMap(nodes)


class Component:
    def __init__(self, image):
        self.data = image.reshape(-1)
        self.height, self.width = image.shape


class Payload:
    def __init__(self, image):
        self.components = [Component(image)]


class Module:
    def __init__(self, frame_id):
        self.frame_id = frame_id


class Buffer:
    def __init__(self, image, frame_id, timestamp_ns):
        self.payload = Payload(image)
        self.module = Module(frame_id)
        self.timestamp_ns = timestamp_ns
        self.queued = False

    def queue(self):
        self.queued = True


class DeviceInfo:
    def __init__(self, serial, model="acA640-750um"):
        self.serial_number, self.model = serial, model


class RemoteDevice:
    def __init__(self, nodemap):
        self.node_map = nodemap


class ImageAcquirer:
    def __init__(self, nodemap, frames):
        self.remote_device = RemoteDevice(nodemap)
        self.frames = list(frames)  # (image, frame_id, timestamp_ns)
        self.acquiring = False
        self.destroyed = False
        nodemap.nodes["TriggerSoftware"] = Node(None, on_execute=self._software_trigger)
        self.software_triggers = 0

    def _software_trigger(self):
        self.software_triggers += 1

    def is_acquiring(self):
        return self.acquiring

    def start(self):
        self.acquiring = True

    def stop(self):
        self.acquiring = False

    def destroy(self):
        self.destroyed = True

    def try_fetch(self, *, timeout):
        if not self.frames:
            return None
        return Buffer(*self.frames.pop(0))


class Harvester:
    """harvesters.core.Harvester's surface: add_file, update, device_info_list, create, reset."""

    instances = []

    def __init__(self, infos=(), acquirer=None):
        self.files, self.updated, self.was_reset = [], False, False
        self.device_info_list = list(infos)
        self.acquirer = acquirer
        self.created = None
        Harvester.instances.append(self)

    def add_file(self, path):
        self.files.append(path)

    def update(self):
        self.updated = True

    def create(self, index):
        self.created = index
        return self.acquirer

    def reset(self):
        self.was_reset = True


def frames(n, shape=(480, 640), ids=None, stamps=None, rng=0):
    g = np.random.default_rng(rng)
    ids = list(range(n)) if ids is None else ids
    stamps = [1_000_000_000 + 8_333_000 * i for i in range(n)] if stamps is None else stamps
    return [(g.integers(0, 4096, shape, dtype=np.uint16), i, t) for i, t in zip(ids, stamps)]
