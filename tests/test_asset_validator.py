"""NVIDIA's omniverse-asset-validator (every rule, every variant) finds nothing in the output that the
input does not already have, and nothing at all in a payload on its own."""
import pytest

import usdfrac
from usdfrac.report import EXIT_OK

from usd_helpers import material_scene

validator = pytest.importorskip("omni.asset_validator", reason="omniverse-asset-validator is not installed "
                                "(a dev extra on Python < 3.13: pip install -e '.[dev]')")


def findings(path, folder):
    """(rule, message, location) of every issue, with the folder's absolute path taken out of messages
    (the output names the input layer by its absolute path, the input by its own name)."""
    results = validator.ValidationEngine(variants=True).validate(str(path))
    issues = set()
    for issue in results.issues():
        location = getattr(issue.at, "path", issue.at)
        message = str(issue.message).replace(f"{folder}/", "")
        issues.add((issue.rule.__name__ if issue.rule else "", message, str(location)))
    return issues


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("validator")
    scene = material_scene(folder)  # the samples, one with a UsdPreviewSurface, one with an MDL material
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_OK, report.to_json()
    return folder, scene, folder / "props.fractured.usda"


def test_output_adds_no_issue_to_the_input(scenes):
    folder, scene, output = scenes
    before, after = findings(scene, folder), findings(output, folder)
    assert before  # the samples have findings of their own (no normals, kind, ascii arrays): the test can see
    # The MDL material's missing module is the input's finding, shown again where the fragments reference it.
    relocated = {issue for issue in after - before
                 if issue[0] == "MaterialPathChecker" and "/Fracture/Looks/Exterior/" in issue[2]
                 and (issue[0], issue[1], "/World/Looks/Stone/Shader.info:mdl:sourceAsset") in before}
    assert after - before - relocated == set()


def test_payloads_alone_are_clean(scenes):
    folder, _, _ = scenes
    payloads = sorted((folder / "props.fractured_payloads").iterdir())
    assert len(payloads) == 8  # per prop: one seed payload and the intact one
    for payload in payloads:
        assert findings(payload, folder) == set(), payload.name
