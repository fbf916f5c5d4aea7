// The 3D view: a three.js scene with orbit controls, the result's glTF (rigged body with its reach clip, guiding
// hand, object, receptacle), part toggles, a close-up of the grasping hand and the reach animation.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

const MAX_FRAME_S = 0.1; // the most animation time one frame advances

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
    this.timer = new THREE.Timer();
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
    this.timer.update();
    const dt = Math.min(this.timer.getDelta(), MAX_FRAME_S); // a stalled page resumes the clip, not skips it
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
  // side: the grasping hand; approach: the sample's approach direction (z-up world, object → hand).
  async load(url, headers, side, approach = [0, -1, 0]) {
    const gltf = await this.loader(headers).loadAsync(url);
    if (this.model) this.scene.remove(this.model);
    this.model = gltf.scene;
    this.side = side;
    this.approach = new THREE.Vector3(approach[0], approach[2], -approach[1]).normalize();  // to y-up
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

  // Everything in view, from beyond where the person stands (seen from the object), turned towards the grasping
  // arm's side and raised; of a few such turns, the first from which the receptacle does not hide the hand.
  overview() {
    const box = new THREE.Box3();
    for (const name of PARTS) {
      const node = this.part(name);
      if (node && node.visible) box.expandByObject(node, true);
    }
    if (box.isEmpty()) return;
    const centre = box.getCenter(new THREE.Vector3());
    const distance = box.getSize(new THREE.Vector3()).length() * 1.3;
    this.controls.target.copy(centre);
    const pelvis = this.part("pelvis")?.getWorldPosition(new THREE.Vector3());
    const obj = this.part("object");
    const wrist = this.wrist();
    const stand = pelvis && obj ? pelvis.clone().sub(new THREE.Box3().setFromObject(obj).getCenter(
      new THREE.Vector3())).setY(0) : this.approach.clone().setY(0);
    if (stand.lengthSq() < 1e-8) stand.set(0, 0, 1);
    stand.normalize();
    const turn = this.side === "left" ? -1 : 1;
    const receptacle = this.part("receptacle");
    const ray = new THREE.Raycaster();
    let eye = null;
    for (const degrees of [35, -35, 70, -70, 0, 110, -110]) {
      const dir = stand.clone().applyAxisAngle(new THREE.Vector3(0, 1, 0), THREE.MathUtils.degToRad(turn * degrees));
      dir.y = 0.45;
      const candidate = centre.clone().addScaledVector(dir.normalize(), distance);
      eye ??= candidate;
      if (!wrist || !receptacle?.visible) break;
      const towards = wrist.clone().sub(candidate);
      ray.set(candidate, towards.clone().normalize());
      ray.far = towards.length();
      if (!ray.intersectObject(receptacle, true).length) {
        eye = candidate;
        break;
      }
    }
    this.camera.position.copy(eye);
  }

  // A three-quarter view (as core/export.approach_views): from where the hand came in (`along`), to the side of the
  // grasping arm (`across`), and above.
  viewDirection(along = 0.9, across = 0.45) {
    const h = this.approach.clone().setY(0);
    if (h.lengthSq() < 1e-8) h.set(0, 0, 1);
    h.normalize();
    const right = new THREE.Vector3().crossVectors(h.clone().negate(), new THREE.Vector3(0, 1, 0));  // the person's
    const side = right.multiplyScalar(this.side === "left" ? -1 : 1);
    return h.multiplyScalar(along).add(side.multiplyScalar(across)).add(new THREE.Vector3(0, 0.45, 0)).normalize();
  }

  wrist() {
    const bone = this.part(`${this.side}_wrist`);
    return bone ? bone.getWorldPosition(new THREE.Vector3()) : null;
  }

  // Frame the grasping hand and the object from close by, from where the hand came in (the receptacle hidden,
  // as in the PNG preview's close-ups, so it hides nothing).
  closeUp() {
    const obj = this.part("object");
    const wrist = this.wrist();
    if (!obj || !wrist) return;
    const centre = new THREE.Box3().setFromObject(obj).getCenter(new THREE.Vector3()).lerp(wrist, 0.3);
    this.setVisible("receptacle", false);
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).addScaledVector(this.viewDirection(0.35, 0.9), 0.4);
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
