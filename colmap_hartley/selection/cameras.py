"""Which camera each image of a model uses: re-assignment, the split of shared cameras, the groups that share one."""

from __future__ import annotations

import numpy as np
import pycolmap

__all__ = ["mean_focal", "reassign_cameras", "shared_camera_groups", "split_cameras"]


def _camera_like(camera: pycolmap.Camera, camera_id: int) -> pycolmap.Camera:
    cam = pycolmap.Camera(model=camera.model_name, width=camera.width, height=camera.height,
                          params=np.array(camera.params, dtype=np.float64), camera_id=int(camera_id))
    cam.has_prior_focal_length = camera.has_prior_focal_length
    return cam


def _check_trivial_rigs(rec: pycolmap.Reconstruction) -> None:
    for rig in rec.rigs.values():
        if rig.num_sensors() != 1:
            raise ValueError(f"rig {rig.rig_id} has {rig.num_sensors()} sensors: only trivial rigs "
                             "(one camera per frame) can be re-assigned")


def reassign_cameras(rec: pycolmap.Reconstruction, cameras: dict[int, pycolmap.Camera],
                     camera_of: dict[int, int]) -> pycolmap.Reconstruction:
    """A new Reconstruction with the same images (ids, names, keypoints, poses), frames (ids) and
    points (ids, tracks), where image `i` uses camera `camera_of[i]` (default: its own) from
    `cameras` (default: `rec`'s). Every camera gets a trivial rig with rig_id = camera_id (COLMAP
    4.2.1: a shared camera is one rig with many frames, one frame per image); frame ids are kept,
    so the model stays consistent with a database that has the same assignment."""
    _check_trivial_rigs(rec)
    cams = {cid: _camera_like(c, cid) for cid, c in rec.cameras.items()}
    cams.update({cid: _camera_like(c, cid) for cid, c in cameras.items()})
    assign = {iid: int(camera_of.get(iid, im.camera_id)) for iid, im in rec.images.items()}
    out = pycolmap.Reconstruction()
    for cid in sorted(set(assign.values())):
        out.add_camera_with_trivial_rig(cams[cid])
    for iid in sorted(rec.images):
        src = rec.images[iid]
        cid = assign[iid]
        frame = pycolmap.Frame()
        frame.frame_id = src.frame_id
        frame.rig_id = cid
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), iid))
        out.add_frame(frame)
        image = pycolmap.Image(name=src.name, keypoints=np.array([p.xy for p in src.points2D]).reshape(-1, 2),
                               camera_id=cid, image_id=iid)
        image.frame_id = src.frame_id
        out.add_image(image)
        if src.has_pose:
            out.frames[src.frame_id].rig_from_world = src.cam_from_world()
            out.register_frame(src.frame_id)
    for pid, p in rec.points3D.items():
        q = pycolmap.Point3D()
        q.xyz = p.xyz
        q.color = p.color
        q.track = pycolmap.Track(list(p.track.elements))
        q.error = p.error
        out.add_point3D_with_id(pid, q)
    return out


def split_cameras(rec: pycolmap.Reconstruction, image_ids=None, new_camera_ids: dict[int, int] | None = None
                  ) -> pycolmap.Reconstruction:
    """Every image in `image_ids` (default: all images of shared cameras) gets its own copy of its
    camera. `new_camera_ids[image_id]` chooses the new id (e.g. the database's per-image camera);
    otherwise the first image of a camera keeps the camera and the others get fresh ids."""
    if image_ids is None:
        image_ids = [i for g in shared_camera_groups(rec).values() for i in g]
    image_ids = sorted(int(i) for i in image_ids)
    next_id = max(rec.cameras) + 1
    cameras, camera_of, kept = {}, {}, set()
    for iid in image_ids:
        src = rec.cameras[rec.images[iid].camera_id]
        if new_camera_ids and iid in new_camera_ids:
            cid = int(new_camera_ids[iid])
        elif src.camera_id not in kept:
            cid = src.camera_id
            kept.add(cid)
        else:
            cid = next_id
            next_id += 1
        cameras[cid] = _camera_like(src, cid)
        camera_of[iid] = cid
    return reassign_cameras(rec, cameras, camera_of)


def shared_camera_groups(rec: pycolmap.Reconstruction) -> dict[int, list[int]]:
    """camera_id -> the registered images that use it, for cameras of more than one image."""
    groups: dict[int, list[int]] = {}
    for iid in rec.reg_image_ids():
        groups.setdefault(rec.images[iid].camera_id, []).append(int(iid))
    return {c: sorted(g) for c, g in groups.items() if len(g) > 1}


def mean_focal(camera: pycolmap.Camera) -> float:
    """The camera's focal length (the mean of fx and fy where it has two)."""
    return float(np.mean([camera.params[i] for i in camera.focal_length_idxs()]))
