"""Write the mesh configs (router-a/b/c, robot-a/b/c, operator, viewer) from ../router-tls.json5.

    python make-mesh.py        (run it after changing the single router's ACL: the mesh keeps the same rules)

The routers get the single router's ACL plus a subject for their peers (certificate CN "router").
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
PORTS = {"a": 7450, "b": 7451, "c": 7452}

_PEER_RULE = """      {
        id: "mesh-peers",
        permission: "allow",
        flows: ["ingress", "egress"],
        messages: ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                   "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        // `**` does not match a verbatim chunk such as @ros2_lv: the ROS 2 graph is named too
        key_exprs: ["**", "@ros2_lv/**"],
      },
"""


def mesh_acl() -> str:
    src = (HERE.parent / "router-tls.json5").read_text()
    acl = src[src.index("  access_control: {") : src.rindex("}")].rstrip()
    acl = acl.replace("    rules: [\n", "    rules: [\n" + _PEER_RULE, 1)
    acl = acl.replace(
        "    subjects: [\n", '    subjects: [\n      { id: "routers", cert_common_names: ["router"] },\n', 1
    )
    return acl.replace(
        "    policies: [\n",
        '    policies: [\n      { id: "mesh-policy", rules: ["mesh-peers"], subjects: ["routers"] },\n',
        1,
    )


def router(name: str) -> str:
    others = ", ".join(f'"tls/localhost:{p}"' for n, p in PORTS.items() if n != name)
    return f'''// Zenoh router "{name}" of a three-router mesh for p3dx-rt (see ../README.md, "A mesh").
// Written by make-mesh.py from ../router-tls.json5: edit that file's ACL, then re-run make-mesh.py.
//
//   cd deploy/zenoh && ./make-test-ca.sh mesh/certs && cd mesh
//   python -m p3dx_rt.services.zenoh.router --config router-{name}.json5
//
// The routers peer with each other over mutual TLS: each lists the others under connect/ (a
// link that is down is retried) and both ends of every router link see the other's certificate,
// whose common name "router" is the ACL subject that may forward everything. (With usrpwd only the
// dialling router is authenticated, so the dialled one could not match its peer to a subject.)
// Clients are matched by their certificates' common names exactly as by the single router:
// the ACL is enforced where a client enters the mesh.
//
// On one machine the routers listen on 127.0.0.1:7450/7451/7452. In a lab each runs on its own
// host (one per operator room or Wi-Fi segment): replace the addresses in listen/ and in the other
// routers' connect/, and name those hosts in the router certificate (make-test-ca.sh certs HOST...).
{{
  mode: "router",
  listen: {{ endpoints: ["tls/127.0.0.1:{PORTS[name]}"] }},
  connect: {{ endpoints: [{others}] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{
    link: {{
      tls: {{
        root_ca_certificate: "certs/ca.crt",
        listen_private_key: "certs/router.key",
        listen_certificate: "certs/router.crt",
        enable_mtls: true,
        connect_private_key: "certs/router.key",
        connect_certificate: "certs/router.crt",
        verify_name_on_connect: true,
      }},
    }},
  }},
{mesh_acl()}
}}
'''


def client(role: str, first: str) -> str:
    order = [first] + [n for n in PORTS if n != first]
    eps = ", ".join(f'"tls/localhost:{PORTS[n]}"' for n in order)
    return f'''// A {role} of the mesh whose nearest router is "{first}": it connects to the first router of the
// list that answers and, when that router dies, to the next one (about 0.1 s on loopback).
// Written by make-mesh.py.
{{
  mode: "client",
  connect: {{ endpoints: [{eps}] }},
  listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{
    link: {{
      tls: {{
        root_ca_certificate: "certs/ca.crt",
        connect_private_key: "certs/{role}.key",
        connect_certificate: "certs/{role}.crt",
        enable_mtls: true,
        verify_name_on_connect: true,
      }},
    }},
  }},
}}
'''


def files() -> dict[str, str]:
    out = {f"router-{n}.json5": router(n) for n in PORTS}
    out.update({f"robot-{n}.json5": client("robot", n) for n in PORTS})
    out["operator.json5"] = client("operator", "c")
    out["viewer.json5"] = client("viewer", "c")
    return out


if __name__ == "__main__":
    for name, text in files().items():
        (HERE / name).write_text(text)
