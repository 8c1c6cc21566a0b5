"""PyTorch transcription of the released trainer's loss computation, for the objective tests.

Transcribed from ``Endo_FASt3r/trainer_end_to_end.py`` (``predict_poses_0`` / ``predict_poses``
after their network calls, ``compute_losses_0``, ``generate_images_pred``,
``compute_reprojection_loss``, ``compute_losses``) and ``layers.py`` (``SpatialTransformer``,
``get_occu_mask_backward``, ``get_corresponding_map``, ``BackprojectDepth``, ``Project3D``,
``disp_to_depth``, ``get_smooth_loss``, ``get_smooth_bright``) at commit 920d17f; the MS-SSIM
is torchmetrics', as in the trainer. The networks are replaced by their outputs, given as
tensors in the trainer's layout (NCHW, keyed like the trainer's ``outputs``), so the project's
objective can be fed the same values. Everything runs in the inputs' dtype (float64 in tests).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchmetrics.image import MultiScaleStructuralSimilarityIndexMeasure

# options.py defaults of the released trainer (and the literals of the code it calls).
RELEASED_OPTIONS = {
    'frame_ids': (0, -1, 1),
    'scales': (0, 1, 2, 3),
    'min_depth': 0.1,
    'max_depth': 150.0,
    'disparity_smoothness': 1e-4,
    'position_smoothness': 1e-3,
    'transform_constraint': 0.01,
    'transform_smoothness': 0.01,
}
SSIM_WEIGHT = 0.9  # compute_reprojection_loss: 0.9 * ms_ssim_loss + 0.1 * l1_loss
OCCLUSION_THRESHOLD = 0.95  # get_occu_mask_backward.forward(flow, th=0.95)


# ------------------------------------------------------------------------------------ layers.py

def disp_to_depth(disp, min_depth, max_depth):
  min_disp = 1 / max_depth
  max_disp = 1 / min_depth
  scaled_disp = min_disp + (max_disp - min_disp) * disp
  depth = 1 / scaled_disp
  return scaled_disp, depth


def _ij_grid(size, dtype):
  vectors = [torch.arange(0, s) for s in size]
  return torch.stack(torch.meshgrid(vectors, indexing='ij'))[None].to(dtype)


def spatial_transformer(src, flow, align_corners=None):
  """``SpatialTransformer(size)(src, flow)``; ``align_corners=None`` is the released call
  (grid_sample's default, False)."""
  new_locs = _ij_grid(flow.shape[2:], flow.dtype) + flow
  shape = flow.shape[2:]
  for i in range(len(shape)):
    new_locs[:, i, ...] = 2 * (new_locs[:, i, ...] / (shape[i] - 1) - 0.5)
  new_locs = new_locs.permute(0, 2, 3, 1)
  new_locs = new_locs[..., [1, 0]]
  return F.grid_sample(src, new_locs, mode='bilinear', padding_mode='border',
                       align_corners=align_corners)


def get_corresponding_map(data):
  B, _, H, W = data.size()
  x = data[:, 0, :, :].view(B, -1)
  y = data[:, 1, :, :].view(B, -1)
  x1 = torch.floor(x)
  x_floor = x1.clamp(0, W - 1)
  y1 = torch.floor(y)
  y_floor = y1.clamp(0, H - 1)
  x0 = x1 + 1
  x_ceil = x0.clamp(0, W - 1)
  y0 = y1 + 1
  y_ceil = y0.clamp(0, H - 1)
  x_ceil_out = x0 != x_ceil
  y_ceil_out = y0 != y_ceil
  x_floor_out = x1 != x_floor
  y_floor_out = y1 != y_floor
  invalid = torch.cat([x_ceil_out | y_ceil_out, x_ceil_out | y_floor_out,
                       x_floor_out | y_ceil_out, x_floor_out | y_floor_out], dim=1)
  corresponding_map = torch.zeros(B, H * W).type_as(data)
  indices = torch.cat([x_ceil + y_ceil * W, x_ceil + y_floor * W, x_floor + y_ceil * W,
                       x_floor + y_floor * W], 1).long()
  values = torch.cat([(1 - torch.abs(x - x_ceil)) * (1 - torch.abs(y - y_ceil)),
                      (1 - torch.abs(x - x_ceil)) * (1 - torch.abs(y - y_floor)),
                      (1 - torch.abs(x - x_floor)) * (1 - torch.abs(y - y_ceil)),
                      (1 - torch.abs(x - x_floor)) * (1 - torch.abs(y - y_floor))], 1)
  values[invalid] = 0
  corresponding_map.scatter_add_(1, indices, values)
  return corresponding_map.view(B, H, W).unsqueeze(1)


def get_occu_mask_backward(flow, th=OCCLUSION_THRESHOLD):
  new_locs = _ij_grid(flow.shape[2:], flow.dtype) + flow
  new_locs = new_locs[:, [1, 0], ...]
  occu_map = get_corresponding_map(new_locs)
  occu_mask = (occu_map > th).float().to(flow.dtype)
  return occu_mask, occu_map


def backproject_depth(depth, inv_K):
  batch_size, _, height, width = depth.shape
  ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing='ij')
  ones = torch.ones(batch_size, 1, height * width, dtype=depth.dtype)
  pix_coords = torch.stack([xs.reshape(-1), ys.reshape(-1)], 0)[None].to(depth.dtype)
  pix_coords = torch.cat([pix_coords.repeat(batch_size, 1, 1), ones], 1)
  cam_points = torch.matmul(inv_K[:, :3, :3], pix_coords)
  cam_points = depth.view(batch_size, 1, -1) * cam_points
  return torch.cat([cam_points, ones], 1)


def project_3d(points, K, T, height, width, eps=1e-7):
  batch_size = points.shape[0]
  P = torch.matmul(K, T)[:, :3, :]
  cam_points = torch.matmul(P, points)
  pix_coords = cam_points[:, :2, :] / (cam_points[:, 2, :].unsqueeze(1) + eps)
  pix_coords = pix_coords.view(batch_size, 2, height, width)
  pix_coords = pix_coords.permute(0, 2, 3, 1)
  pix_coords[..., 0] /= width - 1
  pix_coords[..., 1] /= height - 1
  return (pix_coords - 0.5) * 2


def get_smooth_loss(disp, img):
  grad_disp_x = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])
  grad_disp_y = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])
  grad_img_x = torch.mean(torch.abs(img[:, :, :, :-1] - img[:, :, :, 1:]), 1, keepdim=True)
  grad_img_y = torch.mean(torch.abs(img[:, :, :-1, :] - img[:, :, 1:, :]), 1, keepdim=True)
  grad_disp_x = grad_disp_x * torch.exp(-grad_img_x)
  grad_disp_y = grad_disp_y * torch.exp(-grad_img_y)
  return grad_disp_x.mean() + grad_disp_y.mean()


def get_smooth_bright(transform, target, pred, occu_mask):
  grad_transform_x = torch.mean(torch.abs(transform[:, :, :, :-1] - transform[:, :, :, 1:]), 1,
                                keepdim=True)
  grad_transform_y = torch.mean(torch.abs(transform[:, :, :-1, :] - transform[:, :, 1:, :]), 1,
                                keepdim=True)
  residue = target - pred
  grad_residue_x = torch.mean(torch.abs(residue[:, :, :, :-1] - residue[:, :, :, 1:]), 1,
                              keepdim=True)
  grad_residue_y = torch.mean(torch.abs(residue[:, :, :-1, :] - residue[:, :, 1:, :]), 1,
                              keepdim=True)
  mask_x = occu_mask[:, :, :, :-1]
  mask_y = occu_mask[:, :, :-1, :]
  grad_transform_x = grad_transform_x * torch.exp(-grad_residue_x) * mask_x
  grad_transform_y = grad_transform_y * torch.exp(-grad_residue_y) * mask_y
  return grad_transform_x.sum() / mask_x.sum() + grad_transform_y.sum() / mask_y.sum()


# ------------------------------------------------------------------------------------ trainer

class ReleasedObjective:
  """The loss half of the end-to-end trainer.

  ``inputs``: ('color', f, s) [B, 3, H/2^s, W/2^s] (raw frames; only ('color', 0, s) for
  s > 0 is read), ('K', 0) and ('inv_K', 0) [B, 4, 4]. ``nets``: ('position', s, f),
  ('position_reverse', 0, f) [B, 2, h, w] (only scale 0 of the reverse flow reaches a loss),
  ('transform', s, f) [B, 3, h, w], ('disp', s) [B, 1, h, w], ('cam_T_cam', 0, f) [B, 4, 4].
  The ``losses`` dicts also hold each term's per-scale sum over sources, as
  ('term', name, s), for the metrics.
  """

  def __init__(self, height: int, width: int, flow_align_corners=None, **options):
    self.opt = {**RELEASED_OPTIONS, **options}
    self.height, self.width = height, width
    self.flow_align_corners = flow_align_corners
    self.num_scales = len(self.opt['scales'])
    self.ms_ssim = MultiScaleStructuralSimilarityIndexMeasure(data_range=1.0)

  def _high(self, x):
    return F.interpolate(x, [self.height, self.width], mode='bilinear', align_corners=True)

  def correspondence(self, inputs, nets):
    """``predict_poses_0`` / ``predict_poses`` after their network calls."""
    outputs = {}
    for f_i in self.opt['frame_ids'][1:]:
      for scale in self.opt['scales']:
        outputs[('position', scale, f_i)] = nets[('position', scale, f_i)]
        outputs[('position', 'high', scale, f_i)] = self._high(outputs[('position', scale, f_i)])
        outputs[('registration', scale, f_i)] = spatial_transformer(
            inputs[('color', f_i, 0)], outputs[('position', 'high', scale, f_i)],
            self.flow_align_corners)
      reverse_high = self._high(nets[('position_reverse', 0, f_i)])
      outputs[('occu_mask_backward', 0, f_i)], _ = get_occu_mask_backward(reverse_high)
      for scale in self.opt['scales']:
        outputs[('transform', scale, f_i)] = nets[('transform', scale, f_i)]
        outputs[('transform', 'high', scale, f_i)] = self._high(
            outputs[('transform', scale, f_i)])
        outputs[('refined', scale, f_i)] = (
            outputs[('transform', 'high', scale, f_i)]
            * outputs[('occu_mask_backward', 0, f_i)].detach() + inputs[('color', 0, 0)])
        outputs[('refined', scale, f_i)] = torch.clamp(outputs[('refined', scale, f_i)],
                                                       min=0.0, max=1.0)
    return outputs

  def compute_reprojection_loss(self, pred, target):
    abs_diff = torch.abs(target - pred)
    l1_loss = abs_diff.mean(1, True)
    ms_ssim_loss = 1 - self.ms_ssim(pred, target)
    return SSIM_WEIGHT * ms_ssim_loss + (1 - SSIM_WEIGHT) * l1_loss

  def compute_losses_0(self, inputs, outputs):
    losses = {}
    total_loss = 0
    for scale in self.opt['scales']:
      loss = 0
      loss_smooth_registration = 0
      loss_registration = 0
      color = inputs[('color', 0, scale)]
      for frame_id in self.opt['frame_ids'][1:]:
        occu_mask_backward = outputs[('occu_mask_backward', 0, frame_id)].detach()
        loss_smooth_registration += get_smooth_loss(outputs[('position', scale, frame_id)],
                                                    color)
        loss_registration += (self.compute_reprojection_loss(
            outputs[('registration', scale, frame_id)],
            outputs[('refined', scale, frame_id)].detach())
                              * occu_mask_backward).sum() / occu_mask_backward.sum()
      loss += loss_registration / 2.0
      loss += self.opt['position_smoothness'] * (loss_smooth_registration / 2.0) / (2**scale)
      total_loss += loss
      losses['loss/{}'.format(scale)] = loss
      losses[('term', 'reprojection', scale)] = loss_registration
      losses[('term', 'flow_smoothness', scale)] = loss_smooth_registration
    total_loss /= self.num_scales
    losses['loss'] = total_loss
    return losses

  def generate_images_pred(self, inputs, outputs, nets):
    for scale in self.opt['scales']:
      disp = self._high(nets[('disp', scale)])
      _, depth = disp_to_depth(disp, self.opt['min_depth'], self.opt['max_depth'])
      outputs[('depth', 0, scale)] = depth
      for frame_id in self.opt['frame_ids'][1:]:
        T = nets[('cam_T_cam', 0, frame_id)]
        cam_points = backproject_depth(depth, inputs[('inv_K', 0)])
        pix_coords = project_3d(cam_points, inputs[('K', 0)], T, self.height, self.width)
        outputs[('color', frame_id, scale)] = F.grid_sample(
            inputs[('color', frame_id, 0)], pix_coords, padding_mode='border',
            align_corners=True)

  def compute_losses(self, inputs, outputs, nets):
    losses = {}
    total_loss = 0
    for scale in self.opt['scales']:
      loss = 0
      loss_reprojection = 0
      loss_transform = 0
      loss_cvt = 0
      disp = nets[('disp', scale)]
      color = inputs[('color', 0, scale)]
      for frame_id in self.opt['frame_ids'][1:]:
        occu_mask_backward = outputs[('occu_mask_backward', 0, frame_id)].detach()
        loss_reprojection += (self.compute_reprojection_loss(
            outputs[('color', frame_id, scale)], outputs[('refined', scale, frame_id)])
                              * occu_mask_backward).sum() / occu_mask_backward.sum()
        loss_transform += (torch.abs(
            outputs[('refined', scale, frame_id)]
            - outputs[('registration', 0, frame_id)].detach()).mean(1, True)
                           * occu_mask_backward).sum() / occu_mask_backward.sum()
        loss_cvt += get_smooth_bright(
            outputs[('transform', 'high', scale, frame_id)], inputs[('color', 0, 0)],
            outputs[('registration', scale, frame_id)].detach(), occu_mask_backward)
      mean_disp = disp.mean(2, True).mean(3, True)
      norm_disp = disp / (mean_disp + 1e-7)
      smooth_loss = get_smooth_loss(norm_disp, color)
      loss += loss_reprojection / 2.0
      loss += self.opt['transform_constraint'] * (loss_transform / 2.0)
      loss += self.opt['transform_smoothness'] * (loss_cvt / 2.0)
      loss += self.opt['disparity_smoothness'] * smooth_loss / (2**scale)
      total_loss += loss
      losses['loss/{}'.format(scale)] = loss
      losses[('term', 'reprojection', scale)] = loss_reprojection
      losses[('term', 'transform_constraint', scale)] = loss_transform
      losses[('term', 'transform_smoothness', scale)] = loss_cvt
      losses[('term', 'disparity_smoothness', scale)] = smooth_loss
    total_loss /= self.num_scales
    losses['loss'] = total_loss
    return losses

  def flow_phase(self, inputs, nets):
    """``process_batch_0``'s losses and outputs."""
    outputs = self.correspondence(inputs, nets)
    return self.compute_losses_0(inputs, outputs), outputs

  def main_phase(self, inputs, nets):
    """``process_batch``'s losses and outputs."""
    outputs = self.correspondence(inputs, nets)
    self.generate_images_pred(inputs, outputs, nets)
    return self.compute_losses(inputs, outputs, nets), outputs
