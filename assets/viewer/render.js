// The viewer's WebGL2 renderer: two meshes in two viewports of one canvas (slot 0 on the left,
// slot 1 on the right), per-vertex colours, Lambert shading with a headlight (two-sided, so the
// winding does not matter), and orbit controls: drag to rotate, wheel to zoom, double-click to
// reset. With `linked` set, both views move together.

const VERTEX = `#version 300 es
in vec3 position;
in vec3 normal;
in vec3 color;
uniform mat4 model_view;
uniform mat4 projection;
out vec3 v_normal;
out vec3 v_color;
void main() {
  v_normal = mat3(model_view) * normal;
  v_color = color;
  gl_Position = projection * model_view * vec4(position, 1.0);
}`;

const FRAGMENT = `#version 300 es
precision highp float;
in vec3 v_normal;
in vec3 v_color;
out vec4 out_color;
void main() {
  float d = abs(normalize(v_normal).z);
  out_color = vec4(v_color * (0.3 + 0.7 * d), 1.0);
}`;

/// The canvas's clear colour (the browser test tells the meshes from it).
export const BACKGROUND = [30, 33, 39];

const FOV = Math.PI / 6;

function compile(gl, type, text) {
  const s = gl.createShader(type);
  gl.shaderSource(s, text);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
    throw new Error(`shader did not compile: ${gl.getShaderInfoLog(s)}`);
  }
  return s;
}

function program(gl) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
  gl.bindAttribLocation(p, 0, 'position');
  gl.bindAttribLocation(p, 1, 'normal');
  gl.bindAttribLocation(p, 2, 'color');
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) {
    throw new Error(`shader program did not link: ${gl.getProgramInfoLog(p)}`);
  }
  return p;
}

// Column-major 4x4 matrices.
function multiply(a, b) {
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++) {
    for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      out[c * 4 + r] = s;
    }
  }
  return out;
}

function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2);
  const m = new Float32Array(16);
  m[0] = f / aspect;
  m[5] = f;
  m[10] = (far + near) / (near - far);
  m[11] = -1;
  m[14] = (2 * far * near) / (near - far);
  return m;
}

/// translate(0, 0, -dist) * rotate_x(pitch) * rotate_y(yaw) * scale(s) * translate(-centre).
function modelView(view, centre, scale) {
  const [cy, sy, cp, sp] = [Math.cos(view.yaw), Math.sin(view.yaw), Math.cos(view.pitch), Math.sin(view.pitch)];
  const rot = new Float32Array([cy, sp * sy, -cp * sy, 0, 0, cp, sp, 0, sy, -sp * cy, cp * cy, 0, 0, 0, -view.dist, 1]);
  const model = new Float32Array([scale, 0, 0, 0, 0, scale, 0, 0, 0, 0, scale, 0,
    -centre[0] * scale, -centre[1] * scale, -centre[2] * scale, 1]);
  return multiply(rot, model);
}

/// Area-weighted vertex normals (unnormalized sums; the shader normalizes).
export function vertexNormals(positions, faces) {
  const n = new Float32Array(positions.length);
  for (let f = 0; f < faces.length; f += 3) {
    const [a, b, c] = [faces[f] * 3, faces[f + 1] * 3, faces[f + 2] * 3];
    const u = [positions[b] - positions[a], positions[b + 1] - positions[a + 1], positions[b + 2] - positions[a + 2]];
    const v = [positions[c] - positions[a], positions[c + 1] - positions[a + 1], positions[c + 2] - positions[a + 2]];
    const x = u[1] * v[2] - u[2] * v[1];
    const y = u[2] * v[0] - u[0] * v[2];
    const z = u[0] * v[1] - u[1] * v[0];
    for (const i of [a, b, c]) {
      n[i] += x;
      n[i + 1] += y;
      n[i + 2] += z;
    }
  }
  return n;
}

function defaultView() {
  return { yaw: 0, pitch: 0, dist: 1.05 / Math.sin(FOV / 2) };
}

export class Renderer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext('webgl2', { antialias: true, preserveDrawingBuffer: true });
    if (!gl) {
      throw new Error('this browser offers no WebGL2 context (enable hardware acceleration, or '
        + 'start Chromium with --use-angle=swiftshader --enable-unsafe-swiftshader)');
    }
    this.gl = gl;
    this.program = program(gl);
    this.uModelView = gl.getUniformLocation(this.program, 'model_view');
    this.uProjection = gl.getUniformLocation(this.program, 'projection');
    this.meshes = [null, null];
    this.views = [defaultView(), defaultView()];
    this.linked = true;
    this.pending = false;
    this.listen();
  }

  /// Uploads a mesh to `slot` (positions: Float32Array xyz, faces: Uint32Array abc).
  setMesh(slot, positions, faces) {
    const gl = this.gl;
    const old = this.meshes[slot];
    if (old) {
      gl.deleteVertexArray(old.vao);
      old.buffers.forEach((b) => gl.deleteBuffer(b));
    }
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < positions.length; i += 3) {
      for (let a = 0; a < 3; a++) {
        lo[a] = Math.min(lo[a], positions[i + a]);
        hi[a] = Math.max(hi[a], positions[i + a]);
      }
    }
    const centre = lo.map((l, a) => (l + hi[a]) / 2);
    let r2 = 0;
    for (let i = 0; i < positions.length; i += 3) {
      const d = [0, 1, 2].map((a) => positions[i + a] - centre[a]);
      r2 = Math.max(r2, d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    }
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const attribute = (loc, data) => {
      const b = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
      return b;
    };
    const grey = new Float32Array(positions.length).fill(0.6);
    const buffers = [attribute(0, positions), attribute(1, vertexNormals(positions, faces)), attribute(2, grey)];
    const index = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, index);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, faces, gl.STATIC_DRAW);
    buffers.push(index);
    gl.bindVertexArray(null);
    this.meshes[slot] = {
      vao, buffers, count: faces.length, nVertices: positions.length / 3,
      centre, scale: 1 / Math.max(Math.sqrt(r2), 1e-12),
    };
    this.draw();
  }

  /// Replaces the colours of `slot` (Float32Array rgb in [0, 1], one triple per vertex).
  setColors(slot, colors) {
    const m = this.meshes[slot];
    if (!m || colors.length !== m.nVertices * 3) return;
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, m.buffers[2]);
    gl.bufferData(gl.ARRAY_BUFFER, colors, gl.STATIC_DRAW);
    this.draw();
  }

  /// Draws now (so a screenshot taken next sees the frame; the drawing buffer is preserved).
  draw() {
    const gl = this.gl;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(2, Math.round(this.canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    const half = Math.floor(w / 2);
    gl.useProgram(this.program);
    gl.enable(gl.DEPTH_TEST);
    gl.enable(gl.SCISSOR_TEST);
    gl.clearColor(...BACKGROUND.map((c) => c / 255), 1);
    for (let slot = 0; slot < 2; slot++) {
      const [x, vw] = slot === 0 ? [0, half] : [half, w - half];
      gl.viewport(x, 0, vw, h);
      gl.scissor(x, 0, vw, h);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      const m = this.meshes[slot];
      if (!m) continue;
      const aspect = vw / h;
      // Fit the unit sphere across the narrower side.
      const fovy = aspect >= 1 ? FOV : 2 * Math.atan(Math.tan(FOV / 2) / aspect);
      gl.uniformMatrix4fv(this.uProjection, false, perspective(fovy, aspect, 0.01, 100));
      gl.uniformMatrix4fv(this.uModelView, false, modelView(this.views[slot], m.centre, m.scale));
      gl.bindVertexArray(m.vao);
      gl.drawElements(gl.TRIANGLES, m.count, gl.UNSIGNED_INT, 0);
    }
    gl.bindVertexArray(null);
    this.canvas.dataset.drawn = String(this.meshes.filter(Boolean).length);
  }

  requestDraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.draw();
    });
  }

  /// The views a gesture on `slot` moves.
  targets(slot) {
    return this.linked ? this.views : [this.views[slot]];
  }

  listen() {
    const c = this.canvas;
    const slotAt = (e) => (e.offsetX < c.clientWidth / 2 ? 0 : 1);
    let drag = null;
    c.addEventListener('pointerdown', (e) => {
      drag = { slot: slotAt(e), x: e.clientX, y: e.clientY };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener('pointermove', (e) => {
      if (!drag) return;
      const [dx, dy] = [e.clientX - drag.x, e.clientY - drag.y];
      drag.x = e.clientX;
      drag.y = e.clientY;
      for (const v of this.targets(drag.slot)) {
        v.yaw += dx * 0.01;
        v.pitch = Math.max(-1.55, Math.min(1.55, v.pitch + dy * 0.01));
      }
      this.requestDraw();
    });
    const end = () => { drag = null; };
    c.addEventListener('pointerup', end);
    c.addEventListener('pointercancel', end);
    c.addEventListener('wheel', (e) => {
      e.preventDefault();
      for (const v of this.targets(slotAt(e))) {
        v.dist = Math.max(0.5, Math.min(50, v.dist * Math.exp(e.deltaY * 0.001)));
      }
      this.requestDraw();
    }, { passive: false });
    c.addEventListener('dblclick', (e) => {
      const slot = slotAt(e);
      for (let s = 0; s < 2; s++) {
        if (this.linked || s === slot) this.views[s] = defaultView();
      }
      this.requestDraw();
    });
    window.addEventListener('resize', () => this.requestDraw());
  }

  /// Gives both views the orientation of `slot` (when linking is turned on).
  syncFrom(slot) {
    const v = this.views[slot];
    this.views = [{ ...v }, { ...v }];
    this.requestDraw();
  }
}
