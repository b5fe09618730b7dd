"""A lab's own template: OBJ/PLY mesh with landmark vertex indices and region labels."""

import json

import numpy as np
import pytest

from tracker.model import TemplateError, build_face_model, generic_face, load_template, write_obj, write_ply


def _write_generic(tmp_path, writer, suffix, meta):
    tpl = generic_face()
    path = tmp_path / f"face{suffix}"
    writer(path, tpl.coarse_vertices, tpl.coarse_faces)
    (tmp_path / "face.json").write_text(json.dumps(meta))
    return tpl, path


def _meta(tpl):
    fine = tpl.fine_vertices
    # the generic landmarks are fine-mesh vertices; an own template names vertices of its (coarse) mesh
    lm = {str(n): int(np.argmin(np.linalg.norm(tpl.coarse_vertices - fine[i], axis=1)))
          for n, i in tpl.landmarks.items()}
    regions = {name: np.flatnonzero(tpl.region_labels == k).tolist()
               for k, name in enumerate(tpl.region_names) if name != "rigid"}
    return {"landmarks": lm, "regions": regions}


@pytest.mark.parametrize("writer, suffix", [(write_obj, ".obj"), (write_ply, ".ply")])
def test_own_template_round_trips_the_generic_face(tmp_path, writer, suffix):
    tpl = generic_face()
    meta = _meta(tpl)
    _, path = _write_generic(tmp_path, writer, suffix, meta)
    own = load_template(path)
    assert own.n_coarse == tpl.n_coarse and own.n_fine == tpl.n_fine
    assert np.allclose(own.fine_vertices, tpl.fine_vertices, atol=1e-4)  # OBJ/PLY precision
    assert {n: own.landmarks[n] for n in own.landmarks} == {int(k): v for k, v in meta["landmarks"].items()}
    model = build_face_model(own)
    assert model.n_parameters >= 17


def test_template_without_landmarks_is_rejected(tmp_path):
    _, path = _write_generic(tmp_path, write_obj, ".obj", {"regions": {}})
    with pytest.raises(TemplateError, match="landmarks"):
        load_template(path)


def test_template_with_bad_landmark_index_is_rejected(tmp_path):
    tpl = generic_face()
    _, path = _write_generic(tmp_path, write_obj, ".obj", {"landmarks": {"31": tpl.n_coarse + 5}})
    with pytest.raises(TemplateError, match="31"):
        load_template(path)


def test_template_with_bad_landmark_number_is_rejected(tmp_path):
    _, path = _write_generic(tmp_path, write_obj, ".obj", {"landmarks": {"99": 3}})
    with pytest.raises(TemplateError, match="1..68"):
        load_template(path)


def test_template_missing_its_json_is_rejected(tmp_path):
    tpl = generic_face()
    path = tmp_path / "face.obj"
    write_obj(path, tpl.coarse_vertices, tpl.coarse_faces)
    with pytest.raises(TemplateError, match="no such file"):
        load_template(path)


def test_template_lacking_the_parameters_landmarks_says_which(tmp_path):
    tpl = generic_face()
    meta = _meta(tpl)
    meta["landmarks"] = {k: v for k, v in meta["landmarks"].items() if k not in ("49", "55")}
    _, path = _write_generic(tmp_path, write_obj, ".obj", meta)
    own = load_template(path)
    with pytest.raises(TemplateError, match=r"missing \[.*49.*55"):
        build_face_model(own)
