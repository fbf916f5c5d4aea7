// The 3D view: a three.js scene with orbit controls, the result's glTF (rigged body with its reach clip, guiding
// hand, object, receptacle), part toggles, a close-up of the grasping hand and the reach animation.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

export const PARTS = ["body", "guide_hand", "object", "receptacle"];
export const BACKGROUND = 0xf4f5f7;

export class SceneView {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(BACKGROUND);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 100);
    this.camera.position.set(1.8, 1.6, 2.6);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 0.9, 0);
    this.controls.enableDamping = true;
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x8d8d8d, 2.0));
    const sun = new THREE.DirectionalLight(0xffffff, 2.0);
    sun.position.set(2, 4, 3);
    this.scene.add(sun);
    const grid = new THREE.GridHelper(6, 30, 0xb8bcc4, 0xd8dbe0);
    this.scene.add(grid);
    this.clock = new THREE.Clock();
    this.model = null;
    this.mixer = null;
    this.action = null;
    this.side = "right";
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  frame() {
    const dt = this.clock.getDelta();
    if (this.mixer) this.mixer.update(dt);
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  loader(headers) {
    const loader = new GLTFLoader();
    loader.setRequestHeader(headers);
    return loader;
  }

  // Load a GLB (the rigged scene of a sample) in place of the current one.
  async load(url, headers, side) {
    const gltf = await this.loader(headers).loadAsync(url);
    if (this.model) this.scene.remove(this.model);
    this.model = gltf.scene;
    this.side = side;
    this.model.traverse((o) => { if (o.isSkinnedMesh) o.frustumCulled = false; });  // bounds are the bind pose
    this.scene.add(this.model);
    this.mixer = new THREE.AnimationMixer(this.model);
    const clip = gltf.animations.find((a) => a.name === "reach") || gltf.animations[0];
    this.action = clip ? this.mixer.clipAction(clip) : null;
    if (this.action) {
      this.action.setLoop(THREE.LoopOnce, 1);
      this.action.clampWhenFinished = true;
    }
    this.overview();
    return summary(gltf);
  }

  part(name) {
    return this.model?.getObjectByName(name) || null;
  }

  setVisible(name, visible) {
    const node = this.part(name);
    if (node) node.visible = visible;
  }

  overview() {
    const box = new THREE.Box3();
    for (const name of PARTS) {
      const node = this.part(name);
      if (node && node.visible) box.expandByObject(node, true);
    }
    if (box.isEmpty()) return;
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3()).length();
    this.controls.target.copy(centre);
    const obj = this.part("object");
    const towards = obj ? new THREE.Box3().setFromObject(obj).getCenter(new THREE.Vector3()) : centre;
    const wrist = this.wrist();
    // look from the side where the person stands, a little to the side and above
    const from = wrist ? wrist.clone().sub(towards).setY(0).normalize() : new THREE.Vector3(0, 0, 1);
    const sideways = new THREE.Vector3(-from.z, 0, from.x);
    const eye = centre.clone().addScaledVector(from, size * 0.9).addScaledVector(sideways, size * 0.6);
    eye.y += size * 0.35;
    this.camera.position.copy(eye);
  }

  wrist() {
    const bone = this.part(`${this.side}_wrist`);
    return bone ? bone.getWorldPosition(new THREE.Vector3()) : null;
  }

  // Frame the grasping hand and the object from close by.
  closeUp() {
    const obj = this.part("object");
    const wrist = this.wrist();
    if (!obj || !wrist) return;
    const centre = new THREE.Box3().setFromObject(obj).getCenter(new THREE.Vector3()).lerp(wrist, 0.5);
    const out = wrist.clone().sub(centre).setY(0);
    if (out.lengthSq() < 1e-8) out.set(0, 0, 1);
    out.normalize();
    const side = new THREE.Vector3(-out.z, 0, out.x);
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).addScaledVector(out, 0.25).addScaledVector(side, 0.25).add(
      new THREE.Vector3(0, 0.15, 0));
  }

  play() {
    if (!this.action) return false;
    this.action.reset();
    this.action.play();
    return true;
  }

  get playing() {
    return Boolean(this.action && this.action.isRunning());
  }
}

// What three.js made of a glTF: skinned meshes, bones, influences per vertex, morph targets, clips.
export function summary(gltf) {
  const out = { skinnedMeshes: 0, bones: 0, influences: 0, morphTargets: 0, animations: [], nodes: [] };
  gltf.scene.traverse((o) => {
    if (o.name) out.nodes.push(o.name);
    if (o.isSkinnedMesh) {
      out.skinnedMeshes += 1;
      out.bones = o.skeleton.bones.length;
      out.influences = o.geometry.getAttribute("skinIndex")?.itemSize || 0;
      out.morphTargets = Object.keys(o.geometry.morphAttributes).length ? o.geometry.morphAttributes.position.length : 0;
    }
  });
  out.animations = gltf.animations.map((a) => ({ name: a.name, duration: a.duration, tracks: a.tracks.length }));
  return out;
}
