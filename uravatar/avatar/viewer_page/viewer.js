// uravatar's browser viewer: relights and drives an exported avatar (docs/export.md "The viewer").
// Shading is RGCA's (URAvatar Eqs. (2)-(3)) evaluated per Gaussian in JavaScript whenever the
// light, the frame or the view changes; splatting is 3DGS's EWA projection in WebGL2, blended
// back to front into a float framebuffer in linear radiance and encoded to sRGB at the end, as the
// Python renderer does. Data: data/avatar.js (metadata, environments) and data/frame_NNN.js.
"use strict";

(function () {
  const META = window.URAVATAR_VIEWER;
  const $ = (id) => document.getElementById(id);
  const state = {
    ready: false, error: null, fps: 0, frame: 0, environment: 0, rotation: 0,
    renders: 0, gaussians: 0, view: null,
  };
  window.viewerState = state;

  function fail(message) {
    state.error = String(message);
    $("error").textContent = state.error;
    $("overlay").textContent = "error";
    throw new Error(message);
  }
  if (!META) fail("data/avatar.js is missing: open the viewer folder that 10_export wrote");

  // ------------------------------------------------------------------ decoding

  function base64Bytes(text) {
    const binary = atob(text);
    const bytes = new Uint8Array(binary.length);
    for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    return bytes;
  }

  const HALF = (() => {  // float16 bit pattern -> float32 value
    const table = new Float32Array(65536);
    for (let h = 0; h < 65536; h++) {
      const sign = h & 0x8000 ? -1 : 1, exponent = (h >> 10) & 0x1f, mantissa = h & 0x3ff;
      if (exponent === 0) table[h] = sign * Math.pow(2, -14) * (mantissa / 1024);
      else if (exponent === 31) table[h] = mantissa ? NaN : sign * Infinity;
      else table[h] = sign * Math.pow(2, exponent - 15) * (1 + mantissa / 1024);
    }
    return table;
  })();

  function decodeFrame(text) {
    const bytes = base64Bytes(text);
    const view = new DataView(bytes.buffer);
    const n = META.gaussians, out = {};
    let offset = 0;
    for (const field of META.layout) {
      const values = new Float32Array(n * field.components);
      if (field.dtype === "float32") {
        for (let i = 0; i < values.length; i++) values[i] = view.getFloat32(offset + 4 * i, true);
        offset += 4 * values.length;
      } else {
        for (let i = 0; i < values.length; i++) values[i] = HALF[view.getUint16(offset + 2 * i, true)];
        offset += 2 * values.length;
      }
      out[field.name] = values;
    }
    if (offset !== bytes.length) fail(`frame blob has ${bytes.length} bytes, the layout ${offset}`);
    return out;
  }

  function float32s(text) {
    const bytes = base64Bytes(text);
    const view = new DataView(bytes.buffer), out = new Float32Array(bytes.length / 4);
    for (let i = 0; i < out.length; i++) out[i] = view.getFloat32(4 * i, true);
    return out;
  }

  // ------------------------------------------------------------------ lighting

  const LOBE_CUTOFF = -20;
  const SH_DEGREE = META.sh_degree, SH_COUNT = (SH_DEGREE + 1) * (SH_DEGREE + 1);
  const RECURRENCE = new Map(META.sh_recurrence.map(([l, m, a, b]) => [l * 100 + m, [a, b]]));

  // Real orthonormal SH at a unit direction, index l^2 + l + m: uravatar.render.sh.sh_basis with
  // the recurrence coefficients it exported.
  function shBasis(x, y, z, out) {
    let cosM = 1, sinM = 0;
    for (let m = 0; m <= SH_DEGREE; m++) {
      if (m > 0) { const c = x * cosM - y * sinM; sinM = x * sinM + y * cosM; cosM = c; }
      let prev = RECURRENCE.get(m * 100 + m)[0], prev2 = 0;
      for (let l = m; l <= SH_DEGREE; l++) {
        if (l > m) {
          const [a, b] = RECURRENCE.get(l * 100 + m);
          const next = a * z * prev - b * prev2; prev2 = prev; prev = next;
        }
        if (m === 0) out[l * l + l] = prev;
        else { out[l * l + l + m] = Math.SQRT2 * prev * cosM; out[l * l + l - m] = Math.SQRT2 * prev * sinM; }
      }
    }
    return out;
  }

  function environmentFromRecord(record) {
    return { name: record.name, directions: float32s(record.directions),
             intensities: float32s(record.intensities), thumbnail: record.thumbnail };
  }

  // The environment's lights turned by `degrees` about the body frame's vertical (y) axis.
  function rotatedLights(env, degrees) {
    const angle = degrees * Math.PI / 180, c = Math.cos(angle), s = Math.sin(angle);
    const d = env.directions, k = d.length / 3, out = new Float32Array(d.length);
    for (let i = 0; i < k; i++) {
      const x = d[3 * i], y = d[3 * i + 1], z = d[3 * i + 2];
      out[3 * i] = c * x + s * z; out[3 * i + 1] = y; out[3 * i + 2] = -s * x + c * z;
    }
    return { directions: out, intensities: env.intensities, count: k };
  }

  function lightSH(lights) {
    const sh = new Float64Array(SH_COUNT * 3), basis = new Float64Array(SH_COUNT);
    for (let k = 0; k < lights.count; k++) {
      shBasis(lights.directions[3 * k], lights.directions[3 * k + 1], lights.directions[3 * k + 2], basis);
      for (let i = 0; i < SH_COUNT; i++)
        for (let ch = 0; ch < 3; ch++) sh[3 * i + ch] += basis[i] * lights.intensities[3 * k + ch];
    }
    return sh;
  }

  function brightest(lights, count) {
    const order = Array.from({ length: lights.count }, (_, k) => k);
    const mean = (k) => lights.intensities[3 * k] + lights.intensities[3 * k + 1] + lights.intensities[3 * k + 2];
    order.sort((a, b) => mean(b) - mean(a));
    return order.slice(0, Math.min(count, lights.count));
  }

  function diffuseColours(frame, sh) {
    const n = META.gaussians, C = META.color_coefficients, M = SH_COUNT - C, out = new Float32Array(3 * n);
    const tc = frame.transfer_color, tm = frame.transfer_mono, albedo = frame.albedo;
    for (let g = 0; g < n; g++) {
      let r = 0, gr = 0, b = 0;
      const base = g * C * 3;
      for (let i = 0; i < C; i++) {
        r += tc[base + 3 * i] * sh[3 * i]; gr += tc[base + 3 * i + 1] * sh[3 * i + 1]; b += tc[base + 3 * i + 2] * sh[3 * i + 2];
      }
      const mb = g * M;
      for (let j = 0; j < M; j++) {
        const t = tm[mb + j], i = C + j;
        r += t * sh[3 * i]; gr += t * sh[3 * i + 1]; b += t * sh[3 * i + 2];
      }
      out[3 * g] = Math.max(0, albedo[3 * g] * r);
      out[3 * g + 1] = Math.max(0, albedo[3 * g + 1] * gr);
      out[3 * g + 2] = Math.max(0, albedo[3 * g + 2] * b);
    }
    return out;
  }

  function specularColours(frame, lights, top, eye) {
    const n = META.gaussians, out = new Float32Array(3 * n);
    const p = frame.means, nrm = frame.specular_normals, lam = frame.sharpness, vis = frame.visibility;
    for (let g = 0; g < n; g++) {
      let vx = eye[0] - p[3 * g], vy = eye[1] - p[3 * g + 1], vz = eye[2] - p[3 * g + 2];
      const vl = Math.hypot(vx, vy, vz); vx /= vl; vy /= vl; vz /= vl;
      let nx = nrm[3 * g], ny = nrm[3 * g + 1], nz = nrm[3 * g + 2];
      const nl = Math.hypot(nx, ny, nz); nx /= nl; ny /= nl; nz /= nl;
      const dot = vx * nx + vy * ny + vz * nz;
      const ax = 2 * dot * nx - vx, ay = 2 * dot * ny - vy, az = 2 * dot * nz - vz;
      let r = 0, gr = 0, b = 0;
      for (const k of top) {
        const exponent = lam[g] * (ax * lights.directions[3 * k] + ay * lights.directions[3 * k + 1] + az * lights.directions[3 * k + 2] - 1);
        if (exponent < LOBE_CUTOFF) continue;  // a lobe weight under e^-20 (2e-9) is below float32's resolution of the sum
        const w = Math.exp(exponent);
        r += w * lights.intensities[3 * k]; gr += w * lights.intensities[3 * k + 1]; b += w * lights.intensities[3 * k + 2];
      }
      out[3 * g] = vis[g] * r; out[3 * g + 1] = vis[g] * gr; out[3 * g + 2] = vis[g] * b;
    }
    return out;
  }

  // An 8-bit lat-long image (sRGB) as 32 x 16 block lights at the fitted lights' power, as
  // uravatar.avatar.relight scales library environments.
  function environmentFromImage(image, name) {
    const W = 64, H = 32, canvas = document.createElement("canvas");
    canvas.width = W; canvas.height = H;
    const ctx = canvas.getContext("2d");
    ctx.drawImage(image, 0, 0, W, H);
    const pixels = ctx.getImageData(0, 0, W, H).data;
    const linear = (v) => { v /= 255; return v <= 0.04045 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4); };
    const bw = 32, bh = 16, directions = new Float32Array(bw * bh * 3), intensities = new Float32Array(bw * bh * 3);
    for (let row = 0; row < H; row++) {
      const theta = Math.PI * (row + 0.5) / H, omega = (2 * Math.PI / W) * (Math.PI / H) * Math.sin(theta);
      for (let col = 0; col < W; col++) {
        const phi = 2 * Math.PI * (col + 0.5) / W - Math.PI, k = Math.floor(row / 2) * bw + Math.floor(col / 2);
        const q = 4 * (row * W + col);
        for (let ch = 0; ch < 3; ch++) intensities[3 * k + ch] += linear(pixels[q + ch]) * omega;
        directions[3 * k] += Math.sin(theta) * Math.sin(phi); directions[3 * k + 1] += Math.cos(theta);
        directions[3 * k + 2] += Math.sin(theta) * Math.cos(phi);
      }
    }
    for (let k = 0; k < bw * bh; k++) {
      const l = Math.hypot(directions[3 * k], directions[3 * k + 1], directions[3 * k + 2]);
      for (let c = 0; c < 3; c++) directions[3 * k + c] /= l;
    }
    const power = (values) => { let s = 0; for (let i = 0; i < values.length; i++) s += values[i]; return s / 3; };
    const scale = power(environments[0].intensities) / Math.max(power(intensities), 1e-30);
    for (let i = 0; i < intensities.length; i++) intensities[i] *= scale;
    return { name, directions, intensities, thumbnail: canvas.toDataURL() };
  }

  // ------------------------------------------------------------------ camera

  const CAM = META.camera;
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const l = Math.hypot(a[0], a[1], a[2]); return [a[0] / l, a[1] / l, a[2] / l]; };
  const exportEye = (() => {  // C = -R^T t
    const R = CAM.R, t = CAM.t;
    return [0, 1, 2].map((j) => -(R[0][j] * t[0] + R[1][j] * t[1] + R[2][j] * t[2]));
  })();
  const target = CAM.target;
  const home = (() => {
    const o = sub(exportEye, target), distance = Math.hypot(o[0], o[1], o[2]);
    return { yaw: Math.atan2(o[0], o[2]), pitch: Math.asin(o[1] / distance), distance };
  })();
  const orbit = { ...home };

  // PinholeCamera.look_at (OpenCV axes: x right, y down, z forward), up = +y.
  function viewMatrix() {
    const c = Math.cos(orbit.pitch);
    const eye = [target[0] + orbit.distance * Math.sin(orbit.yaw) * c, target[1] + orbit.distance * Math.sin(orbit.pitch),
                 target[2] + orbit.distance * Math.cos(orbit.yaw) * c];
    const z = norm(sub(target, eye)), up = [0, 1, 0], upz = up[0] * z[0] + up[1] * z[1] + up[2] * z[2];
    const y = norm([-(up[0] - upz * z[0]), -(up[1] - upz * z[1]), -(up[2] - upz * z[2])]);
    const x = cross(y, z), R = [x, y, z];
    const t = R.map((row) => -(row[0] * eye[0] + row[1] * eye[1] + row[2] * eye[2]));
    return { R, t, eye };
  }

  // ------------------------------------------------------------------ WebGL2 splatting

  const params = new URLSearchParams(location.search);
  const scale = Number(params.get("scale") || Math.max(1, Math.floor(512 / CAM.width)));
  const canvas = $("view");
  canvas.width = Math.round(CAM.width * scale); canvas.height = Math.round(CAM.height * scale);
  const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false });
  if (!gl) fail("this browser has no WebGL2");
  if (!gl.getExtension("EXT_color_buffer_float")) fail("this browser cannot render to float textures (EXT_color_buffer_float)");
  const fx = CAM.K[0][0] * scale, fy = CAM.K[1][1] * scale;
  const cx = (CAM.K[0][2] + 0.5) * scale - 0.5, cy = (CAM.K[1][2] + 0.5) * scale - 0.5;
  const SPLAT = META.splat;

  const splatVertex = `#version 300 es
    precision highp float; precision highp int;
    uniform highp sampler2D u_geometry; uniform highp sampler2D u_covariance; uniform highp sampler2D u_colour;
    uniform mat3 u_R; uniform vec3 u_t; uniform vec4 u_intrinsics; uniform vec2 u_size; uniform vec2 u_limits;
    uniform float u_eps2d; uniform float u_near;
    in vec2 a_corner; in uint a_index;
    out vec3 v_colour; out float v_opacity; out vec3 v_conic; out vec2 v_centre; out float v_radius;
    ivec2 texel(uint i, int width) { return ivec2(int(i) % width, int(i) / width); }
    void main() {
      int w = textureSize(u_geometry, 0).x;
      vec4 g = texelFetch(u_geometry, texel(a_index, w), 0);
      vec4 c0 = texelFetch(u_covariance, texel(2u * a_index, w), 0);
      vec4 c1 = texelFetch(u_covariance, texel(2u * a_index + 1u, w), 0);
      vec3 p = u_R * g.xyz + u_t;
      if (p.z < u_near) { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); return; }
      mat3 S = mat3(c0.x, c0.y, c0.z, c0.y, c0.w, c1.x, c0.z, c1.x, c1.y);
      float tx = clamp(p.x / p.z, -u_limits.x, u_limits.x) * p.z, ty = clamp(p.y / p.z, -u_limits.y, u_limits.y) * p.z;
      float fx = u_intrinsics.x, fy = u_intrinsics.y;
      mat3 J = mat3(fx / p.z, 0.0, 0.0, 0.0, fy / p.z, 0.0, -fx * tx / (p.z * p.z), -fy * ty / (p.z * p.z), 0.0);
      mat3 T = J * u_R;
      mat3 cov = T * S * transpose(T);
      float a = cov[0][0] + u_eps2d, b = cov[0][1], c = cov[1][1] + u_eps2d;
      float det = a * c - b * b;
      if (det <= 0.0) { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); return; }
      vec2 centre = vec2(fx * p.x / p.z + u_intrinsics.z, fy * p.y / p.z + u_intrinsics.w);
      float mid = 0.5 * (a + c), radius = 3.0 * sqrt(max(mid + sqrt(max(mid * mid - det, 0.0)), 0.0));
      vec2 pixel = centre + a_corner * (radius + 1.0);
      v_centre = centre; v_conic = vec3(c, -b, a) / det; v_radius = radius;
      v_colour = texelFetch(u_colour, texel(a_index, w), 0).rgb; v_opacity = g.w;
      vec2 ndc = vec2((pixel.x + 0.5) / u_size.x * 2.0 - 1.0, 1.0 - (pixel.y + 0.5) / u_size.y * 2.0);
      gl_Position = vec4(ndc, 0.0, 1.0);
    }`;
  const splatFragment = `#version 300 es
    precision highp float;
    uniform vec2 u_size; uniform vec2 u_alpha;
    in vec3 v_colour; in float v_opacity; in vec3 v_conic; in vec2 v_centre; in float v_radius;
    out vec4 colour;
    void main() {
      vec2 pixel = vec2(gl_FragCoord.x - 0.5, u_size.y - gl_FragCoord.y - 0.5);
      vec2 d = pixel - v_centre;
      if (abs(d.x) > v_radius || abs(d.y) > v_radius) discard;  // the 3-sigma square (pixel_box)
      float power = -0.5 * (v_conic.x * d.x * d.x + v_conic.z * d.y * d.y) - v_conic.y * d.x * d.y;
      if (power > 0.0) discard;
      float alpha = min(u_alpha.y, v_opacity * exp(power));
      if (alpha < u_alpha.x) discard;
      colour = vec4(v_colour * alpha, alpha);
    }`;
  const encodeVertex = `#version 300 es
    in vec2 a_corner; void main() { gl_Position = vec4(a_corner, 0.0, 1.0); }`;
  const encodeFragment = `#version 300 es
    precision highp float;
    uniform highp sampler2D u_image; out vec4 colour;
    float srgb(float v) { v = clamp(v, 0.0, 1.0); return v <= 0.0031308 ? 12.92 * v : 1.055 * pow(v, 1.0 / 2.4) - 0.055; }
    void main() {
      vec3 linear = texelFetch(u_image, ivec2(gl_FragCoord.xy), 0).rgb;
      colour = vec4(srgb(linear.r), srgb(linear.g), srgb(linear.b), 1.0);
    }`;

  function program(vertex, fragment) {
    const compile = (type, source) => {
      const shader = gl.createShader(type);
      gl.shaderSource(shader, source); gl.compileShader(shader);
      if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) fail(gl.getShaderInfoLog(shader));
      return shader;
    };
    const p = gl.createProgram();
    gl.attachShader(p, compile(gl.VERTEX_SHADER, vertex)); gl.attachShader(p, compile(gl.FRAGMENT_SHADER, fragment));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) fail(gl.getProgramInfoLog(p));
    return p;
  }
  const splatProgram = program(splatVertex, splatFragment), encodeProgram = program(encodeVertex, encodeFragment);

  const TEX_WIDTH = 2048;
  function floatTexture(values, texels) {
    const height = Math.ceil(texels / TEX_WIDTH), data = new Float32Array(TEX_WIDTH * height * 4);
    data.set(values);
    const texture = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, texture);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST); gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, TEX_WIDTH, height, 0, gl.RGBA, gl.FLOAT, data);
    return texture;
  }

  const linearTarget = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, linearTarget);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST); gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, canvas.width, canvas.height, 0, gl.RGBA, gl.FLOAT, null);
  const framebuffer = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, linearTarget, 0);
  if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) fail("float framebuffer incomplete");
  if (!gl.getExtension("EXT_float_blend")) fail("this browser cannot blend float32 render targets (EXT_float_blend)");
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);

  const corners = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, corners);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
  const indexBuffer = gl.createBuffer();
  const splatVAO = gl.createVertexArray();
  gl.bindVertexArray(splatVAO);
  let location_ = gl.getAttribLocation(splatProgram, "a_corner");
  gl.bindBuffer(gl.ARRAY_BUFFER, corners); gl.enableVertexAttribArray(location_);
  gl.vertexAttribPointer(location_, 2, gl.FLOAT, false, 0, 0);
  location_ = gl.getAttribLocation(splatProgram, "a_index");
  gl.bindBuffer(gl.ARRAY_BUFFER, indexBuffer); gl.enableVertexAttribArray(location_);
  gl.vertexAttribIPointer(location_, 1, gl.UNSIGNED_INT, 0, 0); gl.vertexAttribDivisor(location_, 1);
  const encodeVAO = gl.createVertexArray();
  gl.bindVertexArray(encodeVAO);
  const fullscreen = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, fullscreen);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 3, -1, -1, 3]), gl.STATIC_DRAW);
  location_ = gl.getAttribLocation(encodeProgram, "a_corner");
  gl.enableVertexAttribArray(location_); gl.vertexAttribPointer(location_, 2, gl.FLOAT, false, 0, 0);
  gl.bindVertexArray(null);

  // ------------------------------------------------------------------ the scene

  const environments = META.environments.map(environmentFromRecord);
  const frames = [];
  let textures = null, colourTexture = null, diffuse = null, dirty = { shading: true, geometry: true };

  function uploadGeometry(frame) {
    const n = META.gaussians, geometry = new Float32Array(4 * n), cov = new Float32Array(8 * n);
    for (let g = 0; g < n; g++) {
      geometry.set(frame.means.subarray(3 * g, 3 * g + 3), 4 * g); geometry[4 * g + 3] = frame.opacities[g];
      cov.set(frame.covariances.subarray(6 * g, 6 * g + 6), 8 * g);
    }
    if (textures) { gl.deleteTexture(textures.geometry); gl.deleteTexture(textures.covariance); }
    textures = { geometry: floatTexture(geometry, n), covariance: floatTexture(cov, 2 * n) };
  }

  function depthOrder(frame, view) {
    const n = META.gaussians, depth = new Float32Array(n), order = new Uint32Array(n), R = view.R, p = frame.means;
    for (let g = 0; g < n; g++) {
      depth[g] = R[2][0] * p[3 * g] + R[2][1] * p[3 * g + 1] + R[2][2] * p[3 * g + 2] + view.t[2];
      order[g] = g;
    }
    order.sort((a, b) => depth[b] - depth[a]);  // far first: back-to-front "over" blending
    return order;
  }

  // interactive: while the view, light or frame is moving, the specular sums only the brightest
  // META.interactive_specular_lights; once still for REFINE_MS the frame is redrawn with all.
  function render(interactive = false) {
    const frame = frames[state.frame];
    const view = viewMatrix();
    const env = environments[state.environment], lights = rotatedLights(env, state.rotation);
    if (dirty.geometry) uploadGeometry(frame);
    if (dirty.shading || dirty.geometry) diffuse = diffuseColours(frame, lightSH(lights));
    const count = interactive ? META.interactive_specular_lights : META.specular_lights;
    const specular = specularColours(frame, lights, brightest(lights, count), view.eye);
    const n = META.gaussians, colours = new Float32Array(4 * n);
    for (let g = 0; g < n; g++)
      for (let c = 0; c < 3; c++) colours[4 * g + c] = diffuse[3 * g + c] + specular[3 * g + c];
    if (colourTexture) gl.deleteTexture(colourTexture);
    colourTexture = floatTexture(colours, n);
    dirty = { shading: false, geometry: false };

    gl.bindBuffer(gl.ARRAY_BUFFER, indexBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, depthOrder(frame, view), gl.DYNAMIC_DRAW);
    gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0, 0, 0, 0); gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(splatProgram);
    gl.enable(gl.BLEND); gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    const u = (name) => gl.getUniformLocation(splatProgram, name);
    const R = view.R;
    gl.uniformMatrix3fv(u("u_R"), false, [R[0][0], R[1][0], R[2][0], R[0][1], R[1][1], R[2][1], R[0][2], R[1][2], R[2][2]]);
    gl.uniform3fv(u("u_t"), view.t);
    gl.uniform4f(u("u_intrinsics"), fx, fy, cx, cy);
    gl.uniform2f(u("u_size"), canvas.width, canvas.height);
    gl.uniform2f(u("u_limits"), SPLAT.fov_clamp * canvas.width / (2 * fx), SPLAT.fov_clamp * canvas.height / (2 * fy));
    gl.uniform1f(u("u_eps2d"), SPLAT.eps2d); gl.uniform1f(u("u_near"), SPLAT.near);
    gl.uniform2f(u("u_alpha"), SPLAT.alpha_min, SPLAT.alpha_max);
    [["u_geometry", textures.geometry], ["u_covariance", textures.covariance], ["u_colour", colourTexture]].forEach(([name, tex], unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit); gl.bindTexture(gl.TEXTURE_2D, tex); gl.uniform1i(u(name), unit);
    });
    gl.bindVertexArray(splatVAO);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, n);
    gl.disable(gl.BLEND);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.useProgram(encodeProgram);
    gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, linearTarget);
    gl.uniform1i(gl.getUniformLocation(encodeProgram, "u_image"), 0);
    gl.bindVertexArray(encodeVAO);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindVertexArray(null);
    state.renders += 1;
    state.view = { R: view.R, t: view.t };
  }

  // ------------------------------------------------------------------ user interface

  const REFINE_MS = 250;
  let needsRender = true, playing = false, lastPlay = 0, refineAt = 0;
  const frameTimes = [];
  function loop(now) {
    if (playing && now - lastPlay > 1000 / 12) {
      lastPlay = now; setFrame((state.frame + 1) % frames.length);
    }
    if (needsRender) {
      const start = performance.now();
      render(true);
      needsRender = false;
      refineAt = now + REFINE_MS;
      frameTimes.push(performance.now() - start);
      if (frameTimes.length > 20) frameTimes.shift();
      const mean = frameTimes.reduce((a, b) => a + b, 0) / frameTimes.length;
      state.fps = 1000 / Math.max(mean, 1e-3);
    } else if (refineAt && now > refineAt) {
      render(false);
      refineAt = 0;
    }
    $("overlay").textContent = `${state.fps.toFixed(1)} fps (render)  ·  ${META.gaussians} Gaussians  ·  ${canvas.width}×${canvas.height}${refineAt ? "" : "  ·  full specular"}`;
    requestAnimationFrame(loop);
  }

  function setEnvironment(index) {
    state.environment = index; dirty.shading = true; needsRender = true;
    $("environment").value = String(index); $("thumb").src = environments[index].thumbnail;
  }
  function setFrame(index) {
    state.frame = index; dirty.geometry = true; needsRender = true;
    $("frame").value = String(index); $("frame-label").textContent = `${index + 1}/${frames.length} ${META.frames[index].label}`;
  }
  function setRotation(degrees) {
    state.rotation = degrees; dirty.shading = true; needsRender = true;
    $("rotation").value = String(degrees); $("rotation-value").textContent = `${degrees}°`;
  }
  function resetView() { Object.assign(orbit, home); needsRender = true; }

  function addEnvironment(env) {
    environments.push(env);
    const option = document.createElement("option");
    option.value = String(environments.length - 1); option.textContent = env.name;
    $("environment").appendChild(option);
    setEnvironment(environments.length - 1);
  }

  function start() {
    $("subject").textContent = `${META.subject}: ${META.gaussians} Gaussians, ${frames.length} frames`;
    environments.forEach((env, i) => {
      const option = document.createElement("option");
      option.value = String(i); option.textContent = env.name; $("environment").appendChild(option);
    });
    $("environment").onchange = (e) => setEnvironment(Number(e.target.value));
    $("rotation").oninput = (e) => setRotation(Number(e.target.value));
    $("frame").max = String(frames.length - 1);
    $("frame").oninput = (e) => setFrame(Number(e.target.value));
    $("play").onclick = () => { playing = !playing; $("play").textContent = playing ? "pause" : "play"; };
    $("reset").onclick = resetView;
    let drag = null;
    canvas.onpointerdown = (e) => { drag = { x: e.clientX, y: e.clientY }; canvas.setPointerCapture(e.pointerId); };
    canvas.onpointerup = () => { drag = null; };
    canvas.onpointermove = (e) => {
      if (!drag) return;
      orbit.yaw -= (e.clientX - drag.x) * 0.01;
      orbit.pitch = Math.max(-1.4, Math.min(1.4, orbit.pitch + (e.clientY - drag.y) * 0.01));
      drag = { x: e.clientX, y: e.clientY }; needsRender = true;
    };
    canvas.onwheel = (e) => {
      e.preventDefault(); orbit.distance = Math.max(0.2, Math.min(3, orbit.distance * Math.exp(e.deltaY * 0.001))); needsRender = true;
    };
    window.ondragover = (e) => e.preventDefault();
    window.ondrop = (e) => {
      e.preventDefault();
      const file = e.dataTransfer.files[0];
      if (!file) return;
      createImageBitmap(file).then((image) => addEnvironment(environmentFromImage(image, file.name)))
        .catch((err) => { $("error").textContent = `could not read ${file.name}: ${err}`; });
    };
    setEnvironment(0); setFrame(0);
    state.gaussians = META.gaussians; state.ready = true;
    requestAnimationFrame(loop);
  }

  // The test hooks: what a person does with the controls, callable from a driver.
  window.viewer = {
    setEnvironment, setFrame, setRotation, resetView, addEnvironment, environmentFromImage,
    orbitBy(yaw, pitch) { orbit.yaw += yaw; orbit.pitch += pitch; needsRender = true; },
    renderNow(interactive = false) { render(interactive); needsRender = false; refineAt = 0; },
  };

  let loaded = 0;
  META.frames.forEach((record, index) => {
    const script = document.createElement("script");
    script.src = record.file;
    script.onload = () => {
      frames[index] = decodeFrame(META.blobs[index]);
      delete META.blobs[index];
      if (++loaded === META.frames.length) start();
    };
    script.onerror = () => fail(`${record.file} did not load`);
    document.body.appendChild(script);
  });
})();
