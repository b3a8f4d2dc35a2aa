"""Headless OpenGL rendering of the ground-truth geometry (moderngl, EGL).

One draw call per frame renders everything into single-channel float32 targets (multiple
render targets), each read back as one contiguous (H, W) array: radial distance, albedo,
cos(incidence), and the backward flow to the previous frame with its occlusion test. The
radial distance is the length of the interpolated camera-space position, not a value
reconstructed from the depth buffer, so it is exact to float precision on planar
triangles (the depth buffer only resolves visibility). The program, framebuffer and the
scene's vertex array are created once; a frame sets a few uniforms (and uploads the
previous frame's distances).

Ground-truth flow: backward flow flow_t such that frame t-1 sampled at
(u + flow_t[0], v + flow_t[1]) lands on frame t's pixel (u, v): the point frame t sees is
moved into camera t-1 and projected (interpolated like the camera-space position: a
point's position in any camera is affine in its world position). A pixel is `occluded`
when that point is not what camera t-1 saw: it projects outside the image or behind the
camera, or any of the four pixels of its bilinear footprint in frame t-1 is not valid or
has a radial distance that differs from the reprojected point's by more than
OCCLUSION_TOLERANCE (1 cm + 1 %). Without a previous frame (frame 0): flow 0, all occluded.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

import numpy as np

from giga_tof_cl.errors import DeviceError

from .camera import Intrinsics

VALID_RANGE_M = (0.3, 10.0)  # DATA.md: ground-truth valid = finite geometry within 0.3-10 m
NEAR, FAR = 0.05, 100.0
OCCLUSION_TOLERANCE = (0.01, 0.01)  # metres + fraction of the reprojected distance

_VERTEX_SHADER = """
#version 330
uniform mat4 world_to_camera;
uniform mat4 world_to_previous;   // the previous frame's camera (the flow's target)
uniform vec4 intrinsics;   // fx, fy, cx, cy
uniform vec2 size;         // width, height
in vec3 in_position;
in vec3 in_normal;
in vec4 in_material;
out vec3 p_cam;
out vec3 p_prev;
out vec3 n_cam;
out vec3 p_world;
flat out vec4 material;
void main() {
    vec4 pc = world_to_camera * vec4(in_position, 1.0);
    p_cam = pc.xyz;
    p_prev = (world_to_previous * vec4(in_position, 1.0)).xyz;
    n_cam = mat3(world_to_camera) * in_normal;
    p_world = in_position;
    material = in_material;
    // Pixel u (integer) has its centre at window x = u + 0.5, i.e. the projection
    // u = fx x / z + cx lands on pixel centres. Image row v = 0 is window row 0, so
    // framebuffer rows come back in image order without a flip.
    float z = pc.z;
    float x_ndc_w = 2.0 * (intrinsics.x * pc.x + (intrinsics.z + 0.5) * z) / size.x - z;
    float y_ndc_w = 2.0 * (intrinsics.y * pc.y + (intrinsics.w + 0.5) * z) / size.y - z;
    float z_ndc_w = z * (FAR + NEAR) / (FAR - NEAR) - 2.0 * FAR * NEAR / (FAR - NEAR);
    gl_Position = vec4(x_ndc_w, y_ndc_w, z_ndc_w, z);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec4 intrinsics;   // fx, fy, cx, cy
uniform bool has_previous;
uniform sampler2D previous_radial;   // frame t-1's radial distance, texel (u, v) = pixel
in vec3 p_cam;
in vec3 p_prev;
in vec3 n_cam;
in vec3 p_world;
flat in vec4 material;   // albedo a, albedo b, pattern id, pattern frequency (1/m)
// one target per output (TARGETS in the Python code); where nothing is drawn all stay 0
layout(location = 0) out float out_radial;
layout(location = 1) out float out_albedo;
layout(location = 2) out float out_cos_incidence;
layout(location = 3) out float out_flow_u;
layout(location = 4) out float out_flow_v;
layout(location = 5) out float out_visible_before;   // 1 - occluded

bool is_valid(float r) { return r >= VALID_RANGE_MIN && r < VALID_RANGE_MAX; }

// the pixel's point seen from camera t-1 at distance r_prev, projected to (u1, v1): does
// every pixel of the bilinear footprint there in frame t-1 see it (within the tolerance)?
bool seen_before(float u1, float v1, float r_prev) {
    ivec2 last = textureSize(previous_radial, 0) - 1;
    if (u1 < 0.0 || u1 > float(last.x) || v1 < 0.0 || v1 > float(last.y)) return false;
    ivec2 p0 = ivec2(floor(vec2(u1, v1)));
    ivec2 p1 = min(p0 + 1, last);
    float tol = OCCLUSION_ABS + OCCLUSION_REL * r_prev;
    vec4 r = vec4(texelFetch(previous_radial, p0, 0).r,
                  texelFetch(previous_radial, ivec2(p1.x, p0.y), 0).r,
                  texelFetch(previous_radial, ivec2(p0.x, p1.y), 0).r,
                  texelFetch(previous_radial, p1, 0).r);
    for (int i = 0; i < 4; i++) {
        if (!is_valid(r[i]) || abs(r[i] - r_prev) > tol) return false;
    }
    return true;
}

uint hash(uvec3 q) {
    uint h = q.x * 1597334677u ^ q.y * 3812015801u ^ q.z * 2798796415u;
    h = (h ^ (h >> 15)) * 2246822519u;
    return h ^ (h >> 13);
}
float lattice(ivec3 c) { return float(hash(uvec3(c + 4096)) & 0xffffu) / 65535.0; }
float value_noise(vec3 x) {
    ivec3 i = ivec3(floor(x));
    vec3 f = fract(x);
    f = f * f * (3.0 - 2.0 * f);
    float n000 = lattice(i), n100 = lattice(i + ivec3(1, 0, 0));
    float n010 = lattice(i + ivec3(0, 1, 0)), n110 = lattice(i + ivec3(1, 1, 0));
    float n001 = lattice(i + ivec3(0, 0, 1)), n101 = lattice(i + ivec3(1, 0, 1));
    float n011 = lattice(i + ivec3(0, 1, 1)), n111 = lattice(i + ivec3(1, 1, 1));
    return mix(mix(mix(n000, n100, f.x), mix(n010, n110, f.x), f.y),
               mix(mix(n001, n101, f.x), mix(n011, n111, f.x), f.y), f.z);
}
void main() {
    vec3 x = p_world * material.w;
    float t;
    int pattern = int(material.z + 0.5);
    if (pattern == 1) {          // checker
        ivec3 c = ivec3(floor(x));
        t = float((c.x + c.y + c.z) & 1);
    } else if (pattern == 2) {   // stripes
        t = step(0.5, fract(x.x + 0.7 * x.y + 0.3 * x.z));
    } else if (pattern == 3) {   // two octaves of value noise
        t = 0.65 * value_noise(x) + 0.35 * value_noise(2.7 * x + 17.0);
    } else {
        t = 0.0;
    }
    out_albedo = clamp(mix(material.x, material.y, t), 0.05, 1.0);
    float r = length(p_cam);
    out_radial = r;
    // cos(incidence) = |n . p| / |p| (normals are turned to face the camera: rooms are
    // seen from inside)
    out_cos_incidence = clamp(abs(dot(normalize(n_cam), p_cam)) / r, 0.0, 1.0);
    // backward flow: where the previous camera sees this point, minus this pixel (u, v),
    // whose centre is at window (u + 0.5, v + 0.5); none behind the previous camera
    out_flow_u = 0.0;
    out_flow_v = 0.0;
    out_visible_before = 0.0;
    if (has_previous && p_prev.z > 1e-6) {
        float u1 = intrinsics.x * p_prev.x / p_prev.z + intrinsics.z;
        float v1 = intrinsics.y * p_prev.y / p_prev.z + intrinsics.w;
        out_flow_u = u1 - (gl_FragCoord.x - 0.5);
        out_flow_v = v1 - (gl_FragCoord.y - 0.5);
        out_visible_before = float(is_valid(r) && seen_before(u1, v1, length(p_prev)));
    }
}
"""

#: the render targets, in the fragment shader's output locations
TARGETS = ("radial", "albedo", "cos_incidence", "flow_u", "flow_v", "visible_before")


@dataclass
class GeometryFrame:
    """Per-pixel ground truth of one rendered view (H, W arrays, float32)."""

    radial: np.ndarray  # radial distance along the pixel ray, metres (0 where no geometry)
    albedo: np.ndarray
    cos_incidence: np.ndarray  # cosine between normal and the direction back to the camera
    valid: np.ndarray  # bool: geometry within VALID_RANGE_M
    pose: np.ndarray  # (4, 4) camera-to-world
    # backward flow (2, H, W) to the previous frame and its occlusion mask (bool), module
    # docstring; without a previous frame 0 and all True
    flow: np.ndarray
    occluded: np.ndarray


def create_context():
    """A headless OpenGL 3.3 context through EGL, or a DeviceError that says what to install."""
    try:
        import moderngl
    except ImportError as e:
        raise DeviceError("the synthetic generator needs moderngl: pip install 'giga-tof-cl[train]'") from e
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:  # moderngl/glcontext raise plain Exceptions for a missing libEGL
        raise DeviceError(
            f"cannot create a headless OpenGL context through EGL ({e}); install the Debian "
            "packages libegl1 and libegl-mesa0 libgl1-mesa-dri (Mesa's llvmpipe renders on the CPU)"
        ) from e


def _gl_finish_releasing_the_gil():
    """glFinish of the OpenGL library moderngl's EGL context uses (glcontext's choice),
    called through ctypes, which releases the GIL during the call; None where not found."""
    name = os.environ.get("GLCONTEXT_LINUX_LIBGL") or ctypes.util.find_library("GL")
    try:
        gl_finish = ctypes.CDLL(name).glFinish
    except (OSError, AttributeError, TypeError):  # TypeError: no library name found
        return None
    gl_finish.argtypes, gl_finish.restype = [], None
    return gl_finish


def _world_to_camera(pose) -> bytes:
    """The uniform of camera-to-world `pose` (4x4): its inverse, column-major float32."""
    return np.linalg.inv(pose).T.astype(np.float32).tobytes()


class Renderer:
    """Renders a Scene from camera poses at fixed intrinsics. Reuse one instance for many
    frames and scenes; `close()` releases the GL objects."""

    def __init__(self, intrinsics: Intrinsics, ctx=None):
        self.intrinsics = intrinsics
        self.ctx = ctx or create_context()
        self._own_ctx = ctx is None
        size = (intrinsics.width, intrinsics.height)
        defines = (f"#define NEAR {NEAR:.6f}\n#define FAR {FAR:.6f}\n"
                   f"#define VALID_RANGE_MIN {VALID_RANGE_M[0]:.6f}\n"
                   f"#define VALID_RANGE_MAX {VALID_RANGE_M[1]:.6f}\n"
                   f"#define OCCLUSION_ABS {OCCLUSION_TOLERANCE[0]:.6f}\n"
                   f"#define OCCLUSION_REL {OCCLUSION_TOLERANCE[1]:.6f}\n")
        vs, fs = (src.replace("#version 330\n", "#version 330\n" + defines, 1)
                  for src in (_VERTEX_SHADER, _FRAGMENT_SHADER))
        self.program = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
        self.program["intrinsics"].value = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.program["size"].value = size
        self._targets = [self.ctx.texture(size, 1, dtype="f4") for _ in TARGETS]
        self._previous_radial = self.ctx.texture(size, 1, dtype="f4")
        self.program["previous_radial"].value = 0  # texture unit 0
        self._depth = self.ctx.depth_renderbuffer(size)
        self.fbo = self.ctx.framebuffer(self._targets, self._depth)
        self._buffers = []
        self.vao = None
        self.scene = None
        # moderngl keeps the GIL while the driver works (llvmpipe rasterises on the CPU):
        # waiting in a ctypes glFinish instead lets the pipeline's simulation and writing
        # threads run Python meanwhile (write_sequence: ~10 % more frames/s, measured)
        self._finish = _gl_finish_releasing_the_gil() or self.ctx.finish

    def set_scene(self, scene):
        for b in self._buffers:
            b.release()
        if self.vao is not None:
            self.vao.release()
        m = scene.mesh
        vertices = np.hstack([m.positions, m.normals, m.material]).astype(np.float32)
        vbo = self.ctx.buffer(vertices.tobytes())
        ibo = self.ctx.buffer(m.indices.astype(np.uint32).tobytes())
        self._buffers = [vbo, ibo]
        self.vao = self.ctx.vertex_array(
            self.program, [(vbo, "3f 3f 4f", "in_position", "in_normal", "in_material")],
            index_buffer=ibo, index_element_size=4)
        self.scene = scene

    def render(self, pose, previous: GeometryFrame | None = None) -> GeometryFrame:
        """The view from camera-to-world `pose`, with the backward flow to `previous` (the
        frame before, rendered by this renderer) and its occlusion mask."""
        if self.vao is None:
            raise RuntimeError("Renderer.set_scene() first")
        pose = np.asarray(pose, np.float64)
        self.program["world_to_camera"].write(_world_to_camera(pose))
        self.program["has_previous"].value = previous is not None
        if previous is not None:
            self.program["world_to_previous"].write(_world_to_camera(previous.pose))
            self._previous_radial.write(np.ascontiguousarray(previous.radial, np.float32))
            self._previous_radial.use(0)
        self.fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.vao.render()
        self._finish()  # the read-backs below then only copy
        # fresh arrays each frame: the returned frame keeps them
        h, w = self.intrinsics.height, self.intrinsics.width
        flow = np.empty((2, h, w), np.float32)
        out = {"flow_u": flow[0], "flow_v": flow[1]}
        for k, name in enumerate(TARGETS):
            a = out.setdefault(name, np.empty((h, w), np.float32))
            self.fbo.read_into(a, attachment=k, components=1, dtype="f4")
        radial = out["radial"]
        valid = (radial >= VALID_RANGE_M[0]) & (radial < VALID_RANGE_M[1])
        return GeometryFrame(radial, out["albedo"], out["cos_incidence"], valid, pose, flow,
                             out["visible_before"] == 0)

    def close(self):
        for obj in self._buffers + self._targets + [self._previous_radial, self._depth, self.fbo,
                                                    self.program]:
            obj.release()
        if self.vao is not None:
            self.vao.release()
        if self._own_ctx:
            self.ctx.release()
