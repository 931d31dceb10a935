// The three.js side: one point cloud (positions and normals of one frame at a time) drawn as round
// splats whose size is given in metres, shaded by a light at the camera or coloured by normal, and
// an orbit camera.

import {
  BufferAttribute,
  BufferGeometry,
  Color,
  PerspectiveCamera,
  Points,
  Scene,
  ShaderMaterial,
  Vector3,
  WebGLRenderer,
} from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

export const BACKGROUND = 0x1d2127;
const FOV_DEG = 35;

const vertexShader = /* glsl */ `
uniform float uSize;
uniform float uPixelsPerUnit;
varying vec3 vNormal;
varying vec3 vViewNormal;
void main() {
  vec4 mv = modelViewMatrix * vec4(position, 1.0);
  gl_Position = projectionMatrix * mv;
  gl_PointSize = max(1.0, uSize * uPixelsPerUnit / -mv.z);
  vNormal = normal;
  vViewNormal = normalize(normalMatrix * normal);
}`;

const fragmentShader = /* glsl */ `
uniform bool uByNormal;
uniform vec3 uColour;
varying vec3 vNormal;
varying vec3 vViewNormal;
void main() {
  vec2 c = gl_PointCoord * 2.0 - 1.0;
  if (dot(c, c) > 1.0) discard;
  vec3 colour;
  if (uByNormal) {
    colour = normalize(vNormal) * 0.5 + 0.5;
  } else {
    // a light at the camera, two-sided (a point has no back face)
    float light = abs(dot(normalize(vViewNormal), vec3(0.0, 0.0, 1.0)));
    colour = uColour * (0.35 + 0.65 * light);
  }
  gl_FragColor = vec4(colour, 1.0);
}`;

export class PointScene {
  /** @param {HTMLCanvasElement} canvas */
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(BACKGROUND, 1);
    this.scene = new Scene();
    this.camera = new PerspectiveCamera(FOV_DEG, 1, 0.01, 100);
    this.camera.position.set(0, 0, 4);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = false;
    this.controls.addEventListener("change", () => (this.dirty = true));
    this.userMoved = false; // the user has turned, zoomed or panned the camera
    this.controls.addEventListener("start", () => (this.userMoved = true));
    this.material = new ShaderMaterial({
      uniforms: {
        uSize: { value: 0.01 },
        uPixelsPerUnit: { value: 1 },
        uByNormal: { value: false },
        uColour: { value: new Color(0xd9c2a7) },
      },
      vertexShader,
      fragmentShader,
    });
    this.points = null;
    this.dirty = true;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const w = Math.max(1, this.canvas.clientWidth);
    const h = Math.max(1, this.canvas.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    const px = h * this.renderer.getPixelRatio();
    this.material.uniforms.uPixelsPerUnit.value = px / (2 * Math.tan((FOV_DEG * Math.PI) / 360));
    this.dirty = true;
  }

  /** A cloud of `count` points; returns its position and normal arrays (N x 3) to fill. */
  setCloud(count) {
    if (this.points) {
      this.scene.remove(this.points);
      this.points.geometry.dispose();
    }
    const geometry = new BufferGeometry();
    geometry.setAttribute("position", new BufferAttribute(new Float32Array(count * 3), 3));
    geometry.setAttribute("normal", new BufferAttribute(new Float32Array(count * 3), 3));
    this.points = new Points(geometry, this.material);
    this.points.frustumCulled = false;
    this.scene.add(this.points);
    this.dirty = true;
    return { positions: geometry.attributes.position.array, normals: geometry.attributes.normal.array };
  }

  /** After the arrays of setCloud were written. */
  cloudChanged() {
    const g = this.points.geometry;
    g.attributes.position.needsUpdate = true;
    g.attributes.normal.needsUpdate = true;
    this.dirty = true;
  }

  /** Looks at the box [lo, hi] (3 numbers each) from the front (+z), the whole box in view. */
  frame(lo, hi) {
    const centre = new Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    const size = new Vector3(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    const half = (FOV_DEG * Math.PI) / 360;
    const fitHeight = size.y / 2 / Math.tan(half);
    const fitWidth = size.x / 2 / (Math.tan(half) * this.camera.aspect);
    const distance = 1.35 * Math.max(fitHeight, fitWidth, 0.5) + size.z / 2;
    this.controls.target.copy(centre);
    this.camera.position.set(centre.x, centre.y, centre.z + distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.dirty = true;
  }

  setPointSize(metres) {
    this.material.uniforms.uSize.value = metres;
    this.dirty = true;
  }

  setColourByNormal(on) {
    this.material.uniforms.uByNormal.value = on;
    this.dirty = true;
  }

  /** Draws if anything changed; true when it drew. */
  render() {
    if (!this.dirty) return false;
    this.renderer.render(this.scene, this.camera);
    this.dirty = false;
    return true;
  }
}
