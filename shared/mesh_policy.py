"""What may cross the router-to-router mesh: everything but the vehicle-only keys (camera frames).

A router started with ``--mesh-interface IFACE`` (the interface its links to the other hosts' routers use)
gets a Zenoh access-control policy that denies, on that interface and in both directions, every message on
:data:`shared.keys.VEHICLE_ONLY_PATTERNS`: a camera frame is never forwarded to another host, a subscription
to frames from another host never reaches this one (so its router does not even try), and no query or reply
for camera keys passes. Keyframes, loops, poses, counts, place descriptors, plans, liveliness and counters
cross. Zenoh enforces it in the router, not the services: a misconfigured or hostile client on the vehicle
cannot push frames onto the mesh. Why an interface and not a user: the routers of a fleet connect without
credentials of a MOPP service, and the interface is what tells "this vehicle" from "the others"
(docs/mesh.md).

>>> acl = mesh_access_control(["eth0"])
>>> acl["default_permission"], acl["subjects"][0]["interfaces"], acl["rules"][0]["key_exprs"]
('allow', ['eth0'], ['**/camera/**'])
"""

from __future__ import annotations

from collections.abc import Sequence

from shared.keys import VEHICLE_ONLY_PATTERNS

# Every message kind a camera key could travel in, or be asked for in (Zenoh 1.x ACL names).
_DENIED_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply")


def mesh_access_control(interfaces: Sequence[str]) -> dict[str, object]:
    """The ``access_control`` section of a mesh router's Zenoh configuration (see the module docstring)."""
    if not interfaces or not all(isinstance(i, str) and i.strip() and len(i) <= 15 for i in interfaces):
        raise ValueError(f"a mesh interface is a network interface name (1-15 characters), got {list(interfaces)!r}")
    return {
        "enabled": True,
        "default_permission": "allow",  # local traffic (loopback) and everything not vehicle-only
        "rules": [{"id": "vehicle-only", "permission": "deny", "flows": ["ingress", "egress"],
                   "messages": list(_DENIED_MESSAGES), "key_exprs": list(VEHICLE_ONLY_PATTERNS)}],
        "subjects": [{"id": "mesh-links", "interfaces": [i.strip() for i in interfaces]}],
        "policies": [{"id": "mesh", "rules": ["vehicle-only"], "subjects": ["mesh-links"]}],
    }
