"""MOPP's bottom layer: the bus contract (keys, messages, file formats) and the runtime every service
runs on. Nothing here knows a service.

The front door names the entry points; each is imported on first use (shared/lazy_exports.py), so that
importing one small module does not load Zenoh.
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "KeySpace": "shared.keys",
    "Message": "shared.messages",
    "MessageError": "shared.messages",
    "decode": "shared.messages",
    "StereoCamera": "shared.camera",
    "Bus": "shared.bus",
    "BusConfig": "shared.config",
    "KittiSequence": "shared.kitti",
    "MessageStore": "shared.store",
    "write_edges_csv": "shared.edgefile",
    "ServiceSpec": "shared.runtime",
    "ServiceContext": "shared.runtime",
    "EndOfStream": "shared.runtime",
    "run_service": "shared.runtime",
    "apply_items": "shared.runtime",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
