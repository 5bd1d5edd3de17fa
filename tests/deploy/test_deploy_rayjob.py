"""The KubeRay addon (deploy/k8s/addons/kuberay): its RayJob runs the base CronJob's re-index steps with
the build on Ray, on pods as locked down as the base's, from a pinned image that holds the package."""

from __future__ import annotations

import re
import shlex
from string import Template

from deploy_helpers import DEPLOY
from manifests_helpers import by_kind, container_env, expand, pod_specs, render

from roboeye_cli.main import build_parser

ADDON = DEPLOY / "k8s" / "addons" / "kuberay"
DOCKERFILE = DEPLOY / "docker" / "reindex-ray.Dockerfile"


def _rayjob_and_addon() -> tuple[dict, dict[str, dict]]:
    docs = render(ADDON)
    (rayjob,) = by_kind(docs, "RayJob").values()
    return rayjob, by_kind(docs, "ConfigMap")


def _pods(rayjob: dict) -> dict[str, dict]:
    cluster = rayjob["spec"]["rayClusterSpec"]
    pods = {"head": cluster["headGroupSpec"]["template"], "submitter": rayjob["spec"]["submitterPodTemplate"]}
    pods |= {f"worker {g['groupName']}": g["template"] for g in cluster["workerGroupSpecs"]}
    return pods


def _script_commands(config_maps: dict[str, dict], env: dict[str, str]) -> list[list[str]]:
    """The entrypoint script's commands, ${VAR}s filled from the head container's environment."""
    text = config_maps["roboeye-reindex-ray-entrypoint"]["data"]["reindex-ray.sh"]
    lines = [line for line in text.splitlines() if line and not line.startswith(("#", "set "))]
    return [shlex.split(Template(line).substitute(env)) for line in lines]


def _cronjob_steps() -> dict[str, list[str]]:
    """The base CronJob's containers by name, as expanded argument lists."""
    docs = render(DEPLOY / "k8s" / "base")
    config_maps = by_kind(docs, "ConfigMap")
    ((_, spec),) = [(n, s) for n, s in pod_specs(docs) if n == "roboeye-reindex"]
    return {
        c["name"]: expand(c["command"] + c.get("args", []), container_env(c, config_maps))
        for c in spec["initContainers"] + spec["containers"]
    }


def test_the_rayjob_runs_the_cronjobs_steps_with_the_build_on_ray():
    rayjob, addon_maps = _rayjob_and_addon()
    assert rayjob["spec"]["entrypoint"] == "bash /entrypoint/reindex-ray.sh"
    head = rayjob["spec"]["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    base_maps = by_kind(render(DEPLOY / "k8s" / "base"), "ConfigMap")
    env = container_env(head, base_maps)
    commands = _script_commands(addon_maps, env)
    steps = _cronjob_steps()
    assert [c[:2] for c in commands] == [steps[s][:2] for s in ("clean", "build", "gate", "promote")]
    parser = build_parser()
    clean, build, gate, promote = (parser.parse_args(c[1:]) for c in commands)
    cron_build, cron_gate = (parser.parse_args(steps[s][1:]) for s in ("build", "gate"))
    assert build.ray == "" and build.ray_actors == int(env["RAY_ACTORS"]), "no address: the job's own cluster"
    workers = rayjob["spec"]["rayClusterSpec"]["workerGroupSpecs"]
    cpus = sum(
        g["replicas"] * int(g["template"]["spec"]["containers"][0]["resources"]["limits"]["cpu"])
        for g in workers
    )
    assert build.ray_actors == cpus, "one actor per worker CPU"
    for field in ("catalog", "out", "stage", "embedder", "scorer", "pool_size", "fusion_weight"):
        assert getattr(build, field) == getattr(cron_build, field), field
    assert vars(gate) | {"func": None} == vars(cron_gate) | {"func": None}
    assert commands[0] == steps["clean"] and commands[-1] == steps["promote"]
    assert clean.func is not None and promote.func is not None


def test_the_ray_pods_are_locked_down_and_mount_what_they_need():
    rayjob, addon_maps = _rayjob_and_addon()
    base = render(DEPLOY / "k8s" / "base")
    claims = set(by_kind(base, "PersistentVolumeClaim"))
    config_maps = set(by_kind(base, "ConfigMap")) | set(addon_maps)
    (policy,) = by_kind(render(ADDON), "NetworkPolicy").values()
    selector = policy["spec"]["podSelector"]["matchLabels"]
    assert policy["spec"]["ingress"] == [{"from": [{"podSelector": {"matchLabels": selector}}]}]
    assert rayjob["spec"]["shutdownAfterJobFinishes"] is True
    (cron,) = by_kind(base, "CronJob").values()
    assert (
        0
        < rayjob["spec"]["activeDeadlineSeconds"]
        <= cron["spec"]["jobTemplate"]["spec"]["activeDeadlineSeconds"]
    )
    for name, pod in _pods(rayjob).items():
        assert selector.items() <= pod["metadata"]["labels"].items(), f"{name} is outside the network policy"
        spec = pod["spec"]
        assert (
            spec["securityContext"]["runAsNonRoot"] is True and spec["automountServiceAccountToken"] is False
        )
        for container in spec["containers"]:
            assert container["securityContext"]["capabilities"]["drop"] == ["ALL"], name
            assert container["securityContext"]["allowPrivilegeEscalation"] is False, name
            assert re.fullmatch(r"[\w./-]+:[\w.-]+", container["image"]), f"{name}: unpinned image"
            assert "memory" in container["resources"]["limits"], name
            mounts = {m["mountPath"]: m for m in container.get("volumeMounts", [])}
            for path in ("/source", "/models"):
                assert path not in mounts or mounts[path].get("readOnly") is True, f"{name} may write {path}"
        for volume in spec.get("volumes", []):
            if "persistentVolumeClaim" in volume:
                assert volume["persistentVolumeClaim"]["claimName"] in claims, volume
            if "configMap" in volume:
                assert volume["configMap"]["name"] in config_maps, volume
    workers = [p for n, p in _pods(rayjob).items() if n.startswith("worker")]
    assert all(
        "/catalog" not in {m["mountPath"] for m in p["spec"]["containers"][0]["volumeMounts"]}
        for p in workers
    ), "only the head writes the publish root"


def test_the_ray_image_is_pinned_and_holds_the_package_with_its_ray_extra():
    text = DOCKERFILE.read_text()
    ray_image = re.search(r"^ARG RAY_IMAGE=(\S+)$", text, re.M).group(1)
    assert re.fullmatch(r"rayproject/ray:[\d.]+-py311-cpu", ray_image)
    rayjob, _ = _rayjob_and_addon()
    assert ray_image.split(":")[1].startswith(rayjob["spec"]["rayClusterSpec"]["rayVersion"] + "-")
    assert re.search(r"ARG TORCH_VERSION=2\.13\.0", text) and "whl/cpu" in text
    assert "pip install --user .[ray]" in text and "grpc_tools.protoc" not in text
    final = text[text.rindex("FROM ") :]
    assert re.search(r"^USER (\d+)", final, re.M).group(1) != "0"
    ignore = (DEPLOY / "docker" / "reindex-ray.Dockerfile.dockerignore").read_text().splitlines()
    assert {"!pyproject.toml", "!setup.py", "!proto/", "roboeye/v1/"} <= set(ignore)
