"""Who may do what on the bus: mutual TLS settings and the router's access-control rules.

In a secure deployment every process is a zenoh client of one router over mutual TLS (``kpam
certs`` makes the CA and a certificate per subject), so all traffic crosses the router, which
admits only certificates of its CA and applies these rules by the certificate's common name
(its *subject*). What a subject sends in is denied unless a rule of its role allows it; what the
router sends out to a subject is allowed (declarations were filtered on the way in).

Roles: each service as itself; ``runner`` for episode runners and tools (`kpam eval`, the demo,
`kpam spy`); ``risk`` for the risk service and its campaigns; ``risk-worker`` for `kpam risk worker`,
a runner that also serves evaluations. So only the simulator serves worlds and truth, only the
controller steps worlds and serves or subscribes to the servo key, only runners reset, and no one
declares another's queryable.
"""

from __future__ import annotations

from pathlib import Path

from common import keys

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query")
SERVE = ("declare_queryable", "reply")
ANY = "*"

# Everyone: watch who is alive, and ask anyone's health.
COMMON = [
    (("declare_liveliness_subscriber", "liveliness_query"), (keys.ALIVE_ALL,)),
    (("query",), (keys.health(ANY, ANY),)),
]

RUNNER = [
    (("query",), (keys.sim_reset(ANY), keys.sim_render(ANY, ANY), keys.sim_record(ANY, ANY), keys.sim_delete(ANY, ANY),
                  keys.truth(ANY, ANY), keys.truth_segmentation(ANY, ANY), "kpam/planner/**", "kpam/perception/**",
                  "kpam/controller/**")),
    (("put",), (keys.ctrl_servo(ANY),)),
    (("declare_subscriber",), (keys.sim_joint_state(ANY, ANY), keys.truth(ANY, ANY), keys.ctrl_status(ANY), "kpam/risk/**")),
]

CAMPAIGN = [  # runs campaigns: asks workers, publishes progress, announces itself
    (("query",), (keys.risk_worker_evaluate(ANY),)),
    (("put",), (keys.risk_progress(ANY, ANY),)),
    (("liveliness_token",), (keys.alive("risk-campaign", ANY),)),
]


def _service(name: str) -> list:
    """What a service needs for itself: serve its own namespace and announce itself."""
    return [(SERVE, (f"kpam/{name}/**",)), (("liveliness_token",), (keys.alive(name, ANY),))]


ROLES: dict[str, list] = {
    "simulator": [*_service("simulator"), (SERVE, ("kpam/truth/**",)),
                  (("put",), (keys.sim_joint_state(ANY, ANY), keys.truth(ANY, ANY)))],
    "planner": _service("planner"),
    "controller": [*_service("controller"), (("query",), (keys.sim_step(ANY, ANY),)),
                   (("declare_subscriber",), (keys.ctrl_servo(ANY),)), (("put",), (keys.ctrl_status(ANY),))],
    "perception": _service("perception"),
    "risk": [(SERVE, (keys.health("risk", ANY),)), (("liveliness_token",), (keys.alive("risk", ANY),)), *RUNNER, *CAMPAIGN],
    "runner": [*RUNNER, *CAMPAIGN],
    "risk-worker": [*_service("risk-worker"), *RUNNER, (SERVE, (keys.risk_worker_evaluate(ANY),)),
                    (("liveliness_token",), (keys.risk_worker_alive(ANY),))],
}


def acl_config() -> dict:
    """The router's ``access_control`` section: default deny, the roles' ingress rules, all egress."""
    rules = [{"id": "egress", "messages": list(MESSAGES), "flows": ["egress"], "permission": "allow", "key_exprs": ["**"]},
             *_rules("common", COMMON)]
    policies = [{"rules": ["egress", *(r["id"] for r in rules if r["id"].startswith("common/"))], "subjects": list(ROLES)}]
    for role, grants in ROLES.items():
        role_rules = _rules(role, grants)
        rules += role_rules
        policies.append({"rules": [r["id"] for r in role_rules], "subjects": [role]})
    subjects = [{"id": role, "cert_common_names": [role]} for role in ROLES]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _rules(prefix: str, grants: list) -> list[dict]:
    return [{"id": f"{prefix}/{i}", "messages": list(messages), "flows": ["ingress"], "permission": "allow", "key_exprs": list(exprs)}
            for i, (messages, exprs) in enumerate(grants)]


def tls_settings(cert_dir: str | Path, subject: str, check: bool = True) -> dict:
    """``transport/link/tls``: this subject's certificate and key, the CA, mutual TLS, names checked
    (``check``: the files exist here; off for a container's paths)."""
    d = Path(cert_dir).resolve() if check else Path(cert_dir)
    missing = [p.name for p in (d / "ca.pem", d / f"{subject}.pem", d / f"{subject}.key") if check and not p.exists()]
    if missing:
        raise FileNotFoundError(f"{d} lacks {', '.join(missing)}: make them with `kpam certs {cert_dir}`")
    cert, key = str(d / f"{subject}.pem"), str(d / f"{subject}.key")
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
            "listen_certificate": cert, "listen_private_key": key, "connect_certificate": cert, "connect_private_key": key}


ZENOHD_CONFIG = Path(__file__).resolve().parent.parent / "docker" / "zenohd.json5"


def zenohd_config(cert_dir: str = "/certs", rest: str = "0.0.0.0:8000") -> dict:
    """The compose router's config (eclipse/zenoh's zenohd): TLS on 7447, the ACL, REST on ``rest``."""
    return {"mode": "router", "listen": {"endpoints": ["tls/0.0.0.0:7447"]}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls_settings(cert_dir, "router", check=False)}},
            "access_control": acl_config(), "plugins": {"rest": {"http_port": rest}}}


if __name__ == "__main__":
    import json

    ZENOHD_CONFIG.write_text("// Generated by `python -m common.access` from common/access.py: do not edit.\n"
                             + json.dumps(zenohd_config(), indent=1) + "\n")
    print(f"wrote {ZENOHD_CONFIG}")
