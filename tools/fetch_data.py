#!/usr/bin/python3
"""Builds DATA_DIR from the packages tools/fetch_data.sh unpacked into DATA_DIR/.cache/x.

Writes objects/ (RGBA sprites + objects.json), textures/, backgrounds/, MANIFEST.json and
LICENSES.md (layout and selection rules: docs/data.md). Run by tools/fetch_data.sh with Debian's
/usr/bin/python3 (python3-pil); not meant to be called by hand.
"""
import argparse
import hashlib
import io
import json
import os
import shutil
import struct
import sys

from PIL import Image

SH3D_VERSION = "1.8-1"
FLUENT_VERSION = "1.1.0"
EMOJI_DS_VERSION = "16.0.0"
MATE_VERSION = "1.26.0-1"
PLASMA_VERSION = "4:5.27.5-2"
GIMP_VERSION = "2.10.34-1+deb12u10"

# Sweet Home 3D libraries: (zip name, id prefix, licence from the Debian copyright file).
SH3D_LIBS = [
    ("BlendSwap-CC-0", "sh3d-cc0", "CC0-1.0"),
    ("BlendSwap-CC-BY", "sh3d-ccby", "CC-BY-3.0"),
    ("KatorLegaz", "sh3d-kl", "CC-BY-3.0-US"),
    ("Scopia", "sh3d-scopia", "CC-BY-3.0"),
]
SH3D_SKIP_CATEGORIES = {"Characters", "Vehicles", "Doors and windows", "Staircases"}
SH3D_MAX_CM = 45.0  # tabletop-sized: largest of width/depth/height at most this

# Sweet Home 3D catalogue name (lowercase) -> our object name. Only these are kept (tabletop things;
# everything else in the catalogues is furniture, fixtures, clothes racks, plugs or switches).
SH3D_KEEP = {
    "alarm clock": "alarm clock", "apple iphone": "mobile phone", "apple ibook": "laptop",
    "apples": "apples", "ashtray": "ashtray", "hashtray": "ashtray", "baby bottle": "baby bottle",
    "basketball": "basketball", "beer bottle": "beer bottle", "beer glass": "beer glass",
    "biplane": "toy airplane", "birthday cake": "birthday cake", "blender": "blender",
    "book": "book", "bottle": "bottle", "bowl": "bowl", "bowl with fruits": "fruit bowl",
    "bowl with salad": "salad bowl", "bread": "bread", "brush": "scrub brush", "butter": "butter",
    "cactus": "cactus", "calendar": "calendar", "camera": "camera", "candle": "candle",
    "car model": "toy car", "card game": "playing cards", "chessboard": "chessboard",
    "chopping board": "cutting board", "clock": "alarm clock", "cocktail glass": "cocktail glass",
    "coffee cup": "coffee cup", "coffee maker": "coffee maker", "coffee mug": "coffee mug",
    "coffee press": "french press", "comb": "comb", "cosmetics pot": "cosmetic jar",
    "creamer": "creamer jug", "cup": "coffee cup", "cup cake": "cupcake", "doll": "doll",
    "drill": "electric drill", "electronic scale": "kitchen scale",
    "espresso kettle": "moka pot", "flacon": "perfume bottle", "flashlight": "flashlight",
    "fork": "fork", "french fries": "french fries", "gift": "gift", "glass": "drinking glass",
    "glasses": "eyeglasses", "glove": "glove", "hamburger": "hamburger", "hammer": "hammer",
    "headphones": "headphones", "hot dog": "hot dog", "joystick": "game controller",
    "keys": "key", "kitchen knife": "kitchen knife", "kitchen scale": "kitchen scale",
    "knife": "table knife", "knife stand": "knife block", "laptop": "laptop",
    "lip stick": "lipstick", "little plant": "potted plant", "medicine bottle": "medicine bottle",
    "medicine box": "medicine box", "milk": "milk carton", "mixer": "stand mixer",
    "mobile phone": "mobile phone", "newspaper": "newspaper",
    "old jar": "jar", "oval plate": "plate", "pencil": "pencil", "penbox": "pen holder",
    "phone": "telephone", "plastic cup": "plastic cup", "plate": "plate", "pottery": "clay pot",
    "puzzle": "jigsaw puzzle", "radio": "radio", "reflex camera": "camera", "ring": "ring",
    "roasted chicken": "roasted chicken", "rubik's cube": "rubik's cube", "ruler": "ruler",
    "salt shaker": "salt shaker", "sandwich maker": "sandwich maker", "scissors": "scissors",
    "screwdriver": "screwdriver", "soap": "soap bottle", "soccer ball": "soccer ball",
    "spice tower": "spice rack", "sponge": "sponge", "spoon": "spoon", "spray bottle": "spray bottle",
    "squeezer": "citrus juicer", "stapler": "stapler", "steak": "steak",
    "succulent plant": "succulent plant", "sugar": "sugar bowl", "sunglasses": "sunglasses",
    "sushi tray": "sushi tray", "table tennis bat": "table tennis paddle", "tablet": "tablet computer",
    "tape": "adhesive tape", "tape measure": "tape measure", "teapot": "teapot",
    "teddy bear": "teddy bear", "text marker": "highlighter", "thermometer": "thermometer",
    "toaster": "toaster", "towel": "hand towel", "toy train": "toy train",
    "tv remote control": "remote control", "vase": "vase", "watch": "wristwatch",
    "wine bottle": "wine bottle", "wireless phone": "cordless phone", "wood toy": "wooden toy",
    "yogurt bottle": "yogurt bottle",
}

# Fluent 3D emoji: emoji-datasource short_name -> our name ("" = the emoji.json `name`, lowercased,
# as is). Only these are kept: tabletop objects, food, drinks, toys, tools, stationery, electronics.
FLUENT_KEEP = {
    # food-fruit, food-vegetable
    "grapes": "", "melon": "", "watermelon": "", "tangerine": "", "lemon": "", "banana": "",
    "pineapple": "", "mango": "", "apple": "", "green_apple": "", "pear": "", "peach": "",
    "cherries": "", "strawberry": "", "blueberries": "", "kiwifruit": "kiwi fruit", "tomato": "",
    "olive": "", "coconut": "", "avocado": "", "eggplant": "", "potato": "", "carrot": "",
    "corn": "corn cob", "hot_pepper": "", "bell_pepper": "", "cucumber": "", "leafy_green": "",
    "broccoli": "", "garlic": "", "onion": "", "peanuts": "", "beans": "", "chestnut": "",
    "ginger_root": "", "pea_pod": "",
    # food-prepared, food-asian, food-sweet
    "bread": "", "croissant": "", "baguette_bread": "baguette", "flatbread": "", "pretzel": "",
    "bagel": "", "pancakes": "", "waffle": "", "cheese_wedge": "", "meat_on_bone": "",
    "poultry_leg": "", "cut_of_meat": "", "bacon": "", "hamburger": "", "fries": "",
    "pizza": "", "hotdog": "", "sandwich": "", "taco": "", "burrito": "", "tamale": "",
    "stuffed_flatbread": "", "falafel": "", "egg": "", "fried_egg": "fried egg",
    "shallow_pan_of_food": "", "stew": "", "fondue": "", "bowl_with_spoon": "",
    "green_salad": "", "popcorn": "", "butter": "", "salt": "", "canned_food": "",
    "bento": "", "rice_cracker": "", "rice_ball": "", "rice": "", "curry": "",
    "ramen": "ramen bowl", "spaghetti": "", "sweet_potato": "", "oden": "", "sushi": "",
    "fried_shrimp": "", "fish_cake": "fish cake", "moon_cake": "", "dango": "", "dumpling": "",
    "fortune_cookie": "", "takeout_box": "", "icecream": "ice cream", "shaved_ice": "",
    "ice_cream": "", "doughnut": "", "cookie": "", "birthday": "", "cake": "", "cupcake": "",
    "pie": "", "chocolate_bar": "", "candy": "", "lollipop": "", "custard": "", "honey_pot": "",
    # drink, dishware
    "baby_bottle": "", "glass_of_milk": "", "coffee": "coffee cup", "teapot": "",
    "tea": "teacup", "sake": "", "champagne": "champagne bottle", "wine_glass": "",
    "cocktail": "", "tropical_drink": "", "beer": "", "tumbler_glass": "drinking glass",
    "cup_with_straw": "", "bubble_tea": "", "beverage_box": "", "mate_drink": "",
    "ice_cube": "", "chopsticks": "", "knife_fork_plate": "plate with cutlery",
    "fork_and_knife": "", "spoon": "", "hocho": "kitchen knife", "jar": "", "amphora": "",
    # event, award-medal
    "jack_o_lantern": "", "balloon": "", "tada": "", "dolls": "", "wind_chime": "",
    "red_envelope": "", "ribbon": "", "reminder_ribbon": "", "gift": "gift",
    "ticket": "", "firecracker": "", "medal": "", "trophy": "", "sports_medal": "medal",
    "first_place_medal": "medal",
    # sport, game, arts & crafts
    "soccer": "", "baseball": "", "softball": "", "volleyball": "", "football": "",
    "rugby_football": "rugby ball", "tennis": "", "flying_disc": "", "bowling": "",
    "table_tennis_paddle_and_ball": "", "badminton_racquet_and_shuttlecock": "",
    "boxing_glove": "", "ice_skate": "", "diving_mask": "", "curling_stone": "",
    "dart": "dartboard", "yo-yo": "", "8ball": "billiard ball", "crystal_ball": "",
    "magic_wand": "", "video_game": "game controller", "joystick": "", "game_die": "",
    "jigsaw": "", "teddy_bear": "", "nesting_dolls": "", "chess_pawn": "",
    "black_joker": "playing cards", "mahjong": "mahjong tile", "frame_with_picture": "",
    "art": "", "thread": "", "sewing_needle": "", "yarn": "", "knot": "",
    # clothing and accessories (small ones)
    "eyeglasses": "", "dark_sunglasses": "", "goggles": "", "necktie": "", "scarf": "",
    "gloves": "glove", "socks": "", "folding_hand_fan": "", "purse": "", "handbag": "", "pouch": "",
    "school_satchel": "school bag", "mans_shoe": "shoe", "athletic_shoe": "sneaker",
    "hiking_boot": "", "womans_flat_shoe": "", "high_heel": "", "sandal": "sandal",
    "ballet_shoes": "", "boot": "boots", "hair_pick": "", "crown": "", "tophat": "",
    "mortar_board": "", "billed_cap": "baseball cap", "prayer_beads": "", "lipstick": "",
    "ring": "", "gem": "gemstone",
    # sound, music, instruments
    "postal_horn": "", "bell": "", "mega": "megaphone", "studio_microphone": "",
    "microphone": "", "headphones": "headphones", "radio": "", "saxophone": "", "accordion": "",
    "guitar": "", "musical_keyboard": "", "trumpet": "", "violin": "", "banjo": "",
    "drum_with_drumsticks": "drum", "maracas": "", "flute": "",
    # phone, computer, light & video
    "iphone": "mobile phone", "phone": "telephone", "telephone_receiver": "", "pager": "", "fax": "",
    "battery": "", "electric_plug": "", "computer": "laptop", "desktop_computer": "",
    "printer": "", "keyboard": "", "three_button_mouse": "", "trackball": "", "minidisc": "",
    "floppy_disk": "", "cd": "", "abacus": "", "movie_camera": "", "film_projector": "",
    "clapper": "", "tv": "", "camera": "", "camera_with_flash": "camera", "video_camera": "",
    "vhs": "", "mag": "magnifying glass", "candle": "", "bulb": "light bulb",
    "flashlight": "flashlight", "diya_lamp": "",
    # book-paper, money, mail, writing, office, lock
    "notebook_with_decorative_cover": "", "closed_book": "book", "book": "book", "books": "",
    "notebook": "", "ledger": "", "scroll": "", "page_facing_up": "sheet of paper",
    "newspaper": "", "rolled_up_newspaper": "", "bookmark": "", "label": "",
    "moneybag": "", "coin": "", "dollar": "banknote", "euro": "banknote",
    "credit_card": "", "receipt": "", "email": "", "inbox_tray": "letter tray",
    "package": "parcel", "pencil2": "", "lower_left_fountain_pen": "",
    "lower_left_ballpoint_pen": "", "lower_left_paintbrush": "", "lower_left_crayon": "",
    "memo": "memo pad", "briefcase": "", "file_folder": "", "date": "", "calendar": "calendar",
    "spiral_note_pad": "", "card_index": "", "clipboard": "", "pushpin": "", "paperclip": "",
    "straight_ruler": "ruler", "triangular_ruler": "", "scissors": "scissors",
    "card_file_box": "", "lock": "padlock", "unlock": "padlock", "key": "", "old_key": "",
    # tool, science, medical, household, other
    "hammer": "", "boomerang": "", "carpentry_saw": "", "wrench": "", "screwdriver": "",
    "nut_and_bolt": "", "gear": "", "compression": "", "scales": "", "hook": "",
    "toolbox": "", "magnet": "", "alembic": "", "test_tube": "", "petri_dish": "",
    "microscope": "", "telescope": "", "syringe": "", "pill": "", "adhesive_bandage": "",
    "stethoscope": "", "mouse_trap": "", "razor": "", "lotion_bottle": "", "safety_pin": "",
    "basket": "", "roll_of_paper": "", "bucket": "", "soap": "", "toothbrush": "",
    "sponge": "", "nazar_amulet": "", "identification_card": "",
}

# Split quotas: (split, {source kind: count}); filled in this order over the name groups sorted by
# sha256(name); everything left over is "test".
SPLIT_QUOTAS = [
    ("distractor", {"sh3d": 3, "fluent": 3}),
    ("train", {"sh3d": 45, "fluent": 45}),
]

# Table textures: (path inside the sh3f zips, kind). Sweet Home 3D libraries only; CC0 or CC-BY.
SH3D_TEXTURES = [
    ("BlendSwap-CC-0/blendswap-cc-0/islandExtension/american_oak.jpg", "wood"),
    ("BlendSwap-CC-0/blendswap-cc-0/table/Wood_013_COLOR.jpg", "wood"),
    ("BlendSwap-CC-0/blendswap-cc-0/islandExtension/marble_14.jpg", "marble"),
    ("BlendSwap-CC-0/blendswap-cc-0/tableWithTablecloth/red_checked.jpg", "fabric"),
    ("BlendSwap-CC-BY/blendswap-cc-by/table/Tabletop-light.jpg", "wood"),
    ("BlendSwap-CC-BY/blendswap-cc-by/simpleDesk/Wood1.jpg", "wood"),
    ("BlendSwap-CC-BY/blendswap-cc-by/workbench/beech.jpg", "wood"),
    ("BlendSwap-CC-BY/blendswap-cc-by/fountain/white-marble.jpg", "marble"),
    ("Scopia/scopia/wooden_office_pear_table/pear_wood.jpg", "wood"),
    ("Scopia/scopia/round-table/oaktexture.jpg", "wood"),
    ("Scopia/scopia/wooden_office_teak_table/teak_tile.jpg", "wood"),
    ("Scopia/scopia/wooden_office_alder_table/alder_tileable.jpg", "wood"),
    ("Scopia/scopia/table-on-trestles/texture-bois.jpg", "wood"),
    ("Scopia/scopia/captains-bed/woodtexture.jpg", "wood"),
    ("Scopia/scopia/child_swing/pine-wood.jpg", "wood"),
    ("Scopia/scopia/parque/burlwood2.jpg", "wood"),
    ("Scopia/scopia/rattanTable/textureRattan.jpg", "other"),
    ("Scopia/scopia/bathroom_vanity/marble_public_dom_clair.jpg", "marble"),
    ("Scopia/scopia/folded_clothes/blue-fabric.jpg", "fabric"),
    ("Scopia/scopia/hammock/fabricTexture.jpg", "fabric"),
    ("Scopia/scopia/convertible-sofa-BZ-closed/texturefabric.jpg", "fabric"),
    ("Scopia/scopia/stoneGrillDevice/textureStone.jpg", "stone"),
    ("Scopia/scopia/aquarium/granite.jpg", "stone"),
]
# GIMP patterns (usr/share/gimp/2.0/patterns/...): table-like surfaces at least 128 px.
GIMP_PATTERNS = [
    ("Wood/wood1.pat", "wood"), ("Wood/wood2.pat", "wood"), ("Wood/wood3.pat", "wood"),
    ("Wood/wood4.pat", "wood"), ("Wood/wood5.pat", "wood"), ("Wood/walnut.pat", "wood"),
    ("Wood/pine.pat", "wood"), ("Wood/burlwood.pat", "wood"), ("Wood/parque1.pat", "wood"),
    ("Stone/marble1.pat", "marble"), ("Stone/marble2.pat", "marble"),
    ("Stone/marble3.pat", "marble"), ("Stone/pink_marble.pat", "marble"),
    ("Stone/granite1.pat", "stone"), ("Stone/slate.pat", "stone"), ("Fabric/burlap.pat", "fabric"),
]
GIMP_MIN_PX = 128

MATE_PHOTOS = ["Blinds", "Dune", "FreshFlower", "Garden", "GreenMeadow", "LadyBird", "RainDrops",
               "Storm", "TwoWings", "YellowFlower"]
PLASMA_PHOTOS = ["BytheWater", "ColdRipple", "ColorfulCups", "DarkestHour", "EveningGlow",
                 "FallenLeaf", "Grey", "Kite", "OneStandsOut", "Path", "summer_1am"]
MAX_SIDE = 1920


def fail(msg):
    print("fetch_data.py: " + msg, file=sys.stderr)
    sys.exit(1)


def log(msg):
    print("fetch_data: " + msg, flush=True)


def read_properties(path):
    """Java .properties (latin-1, \\uXXXX escapes); enough for PluginFurnitureCatalog."""
    out = {}
    with open(path, encoding="latin-1") as f:
        for line in f:
            line = line.strip()
            if not line or line[0] in "#!" or "=" not in line:
                continue
            k, v = line.split("=", 1)
            v = v.strip()
            if "\\u" in v:
                v = v.encode("latin-1").decode("unicode_escape")
            out[k.strip()] = v
    return out


def save_rgba_png(img, dst):
    img = img.convert("RGBA")
    alpha = img.getchannel("A")
    lo, hi = alpha.getextrema()
    if hi == 0:
        return "alpha is zero everywhere"
    if lo == 255:
        return "no transparent pixel (not a cut-out)"
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    img.save(dst, optimize=True)
    return None


def sh3d_candidates(x):
    items = []
    for lib, prefix, lic in SH3D_LIBS:
        root = os.path.join(x, "sh3f", lib)
        p = read_properties(os.path.join(root, "PluginFurnitureCatalog.properties"))
        nums = sorted({int(k.split("#")[1]) for k in p if k.startswith("name#")})
        for n in nums:
            g = lambda k: p.get("%s#%d" % (k, n), "")
            raw = g("name").strip().lower()
            if raw not in SH3D_KEEP or g("category") in SH3D_SKIP_CATEGORIES:
                continue
            try:
                dims = [float(g("width")), float(g("depth")), float(g("height"))]
            except ValueError:
                continue
            if max(dims) > SH3D_MAX_CM:
                continue
            items.append({
                "id": "%s-%04d" % (prefix, n), "name": SH3D_KEEP[raw], "kind": "sh3d",
                "src": os.path.join(root, g("icon").lstrip("/")),
                "source": "sweethome3d-furniture %s %s" % (SH3D_VERSION, lib), "license": lic,
                "title": g("name"), "creator": g("creator") or lib,
            })
    return items


def fluent_candidates(x):
    ds = os.path.join(x, "npm", "emoji-datasource-%s" % EMOJI_DS_VERSION, "package", "emoji.json")
    assets = os.path.join(x, "npm", "lobehub-fluent-emoji-3d-%s" % FLUENT_VERSION, "package",
                          "assets")
    with open(ds, encoding="utf-8") as f:
        emoji = json.load(f)
    by_short = {e["short_name"]: e for e in emoji}
    missing = sorted(k for k in FLUENT_KEEP if k not in by_short)
    if missing:
        fail("%s: short_names not found: %s" % (ds, ", ".join(missing)))
    items = []
    for short in sorted(FLUENT_KEEP):
        e = by_short[short]
        name = FLUENT_KEEP[short] or e["name"].lower().replace("_", " ")
        src = os.path.join(assets, e["unified"].lower() + ".webp")
        if not os.path.exists(src):
            fail("%s: no image for %s (%s)" % (assets, short, e["unified"]))
        items.append({
            "id": "fluent-" + e["unified"].lower(), "name": name, "kind": "fluent", "src": src,
            "source": "@lobehub/fluent-emoji-3d %s" % FLUENT_VERSION, "license": "MIT",
            "title": e["name"].lower(), "creator": "Microsoft (Fluent Emoji)",
        })
    return items


def assign_splits(items):
    groups = {}
    for it in items:
        groups.setdefault(it["name"], []).append(it)
    order = sorted(groups, key=lambda n: hashlib.sha256(n.encode()).hexdigest())
    left = [(s, dict(q)) for s, q in SPLIT_QUOTAS]
    for name in order:
        g = groups[name]
        need = {}
        for it in g:
            need[it["kind"]] = need.get(it["kind"], 0) + 1
        split = "test"
        for s, q in left:
            if all(q.get(k, 0) >= c for k, c in need.items()):
                for k, c in need.items():
                    q[k] -= c
                split = s
                break
        for it in g:
            it["split"] = split
    for s, q in left:
        if any(q.values()):
            fail("split %s: could not fill the quota, still missing %s" % (s, q))


def pat_to_image(path):
    with open(path, "rb") as f:
        b = f.read()
    hs, _ver, w, h, bpp = struct.unpack(">5I", b[:20])
    if b[20:24] != b"GPAT":
        fail(path + ": not a GIMP pattern (no GPAT magic)")
    mode = {1: "L", 2: "LA", 3: "RGB", 4: "RGBA"}[bpp]
    return Image.frombytes(mode, (w, h), b[hs:hs + w * h * bpp])


def save_rgb(img, dst, quality=92):
    img = img.convert("RGB")
    if max(img.size) > MAX_SIDE:
        s = MAX_SIDE / max(img.size)
        img = img.resize((round(img.width * s), round(img.height * s)), Image.LANCZOS)
    img.save(dst, quality=quality)
    return img.size


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--data-version", type=int, required=True)
    a = ap.parse_args()
    x = os.path.join(a.cache, "x")
    out = a.out
    for sub in ("objects", "textures", "backgrounds"):
        shutil.rmtree(os.path.join(out, sub), ignore_errors=True)
        os.makedirs(os.path.join(out, sub))

    # --- objects
    items = sh3d_candidates(x) + fluent_candidates(x)
    log("objects: %d candidates (%d Sweet Home 3D, %d Fluent 3D)" % (
        len(items), sum(i["kind"] == "sh3d" for i in items),
        sum(i["kind"] == "fluent" for i in items)))
    kept = []
    for it in items:
        sub = "sh3d" if it["kind"] == "sh3d" else "fluent"
        it["file"] = "%s/%s.png" % (sub, it["id"])
        why = save_rgba_png(Image.open(it["src"]), os.path.join(out, "objects", it["file"]))
        if why:
            log("objects: skipping %s (%s): %s" % (it["id"], it["name"], why))
            continue
        kept.append(it)
    ids = [i["id"] for i in kept]
    if len(ids) != len(set(ids)):
        fail("duplicate object ids")
    assign_splits(kept)
    kept.sort(key=lambda i: ({"train": 0, "test": 1, "distractor": 2}[i["split"]], i["id"]))
    with open(os.path.join(out, "objects", "objects.json"), "w", encoding="utf-8") as f:
        json.dump({"version": 1, "objects": [
            {k: i[k] for k in ("id", "name", "file", "source", "license", "split")} for i in kept
        ]}, f, indent=1, ensure_ascii=False)
        f.write("\n")
    counts = {}
    for i in kept:
        key = "objects_%s_%s" % (i["split"], i["kind"])
        counts[key] = counts.get(key, 0) + 1
    for s in ("train", "test", "distractor"):
        counts["objects_" + s] = sum(i["split"] == s for i in kept)
    log("objects: %d train, %d test, %d distractor" % (
        counts["objects_train"], counts["objects_test"], counts["objects_distractor"]))

    # --- textures
    textures, seen = [], set()
    for rel, kind in SH3D_TEXTURES:
        src = os.path.join(x, "sh3f", rel)
        with open(src, "rb") as f:
            data = f.read()
        h = hashlib.sha256(data).hexdigest()
        if h in seen:
            continue
        seen.add(h)
        lib = rel.split("/")[0]
        lic = {l: c for l, _, c in SH3D_LIBS}[lib]
        name = "sh3d-%s-%s.jpg" % (lib.lower(), os.path.splitext(os.path.basename(rel))[0])
        img = Image.open(io.BytesIO(data))
        if img.mode == "RGB" and img.format == "JPEG":
            shutil.copyfile(src, os.path.join(out, "textures", name))
        else:
            save_rgb(img, os.path.join(out, "textures", name))
        textures.append({"file": name, "kind": kind,
                         "source": "sweethome3d-furniture %s %s" % (SH3D_VERSION, lib),
                         "license": lic, "title": rel.split("/")[-2],
                         "creator": lib})
    pat_root = os.path.join(x, "gimp-data", "usr/share/gimp/2.0/patterns")
    for rel, kind in GIMP_PATTERNS:
        img = pat_to_image(os.path.join(pat_root, rel))
        if min(img.size) < GIMP_MIN_PX:
            continue
        name = "gimp-%s.png" % os.path.splitext(os.path.basename(rel))[0]
        img.convert("RGB").save(os.path.join(out, "textures", name), optimize=True)
        textures.append({"file": name, "kind": kind, "source": "gimp-data %s" % GIMP_VERSION,
                         "license": "GPL-3+"})
    wood = os.path.join(x, "mate-backgrounds", "usr/share/backgrounds/mate/nature/Wood.jpg")
    save_rgb(Image.open(wood), os.path.join(out, "textures", "mate-Wood.jpg"))
    textures.append({"file": "mate-Wood.jpg", "kind": "wood",
                     "source": "mate-backgrounds %s" % MATE_VERSION, "license": "GPL-2+"})
    with open(os.path.join(out, "textures", "textures.json"), "w", encoding="utf-8") as f:
        json.dump({"textures": [{k: t[k] for k in ("file", "kind", "source", "license")}
                                for t in textures]}, f, indent=1)
        f.write("\n")
    counts["textures"] = len(textures)
    for t in textures:
        counts["textures_" + t["kind"]] = counts.get("textures_" + t["kind"], 0) + 1
    log("textures: %d" % len(textures))

    # --- backgrounds
    bgs = []
    mate_dir = os.path.join(x, "mate-backgrounds", "usr/share/backgrounds/mate/nature")
    for n in MATE_PHOTOS:
        name = "mate-%s.jpg" % n
        save_rgb(Image.open(os.path.join(mate_dir, n + ".jpg")),
                 os.path.join(out, "backgrounds", name), quality=90)
        bgs.append({"file": name, "source": "mate-backgrounds %s" % MATE_VERSION,
                    "license": "GPL-2+"})
    plasma_dir = os.path.join(x, "plasma-workspace-wallpapers", "usr/share/wallpapers")
    for n in PLASMA_PHOTOS:
        img_dir = os.path.join(plasma_dir, n, "contents", "images")
        files = sorted(os.listdir(img_dir),
                       key=lambda f: -int(f.split("x")[0]) if f.split("x")[0].isdigit() else 0)
        if not files:
            fail(img_dir + ": no images")
        name = "plasma-%s.jpg" % n
        save_rgb(Image.open(os.path.join(img_dir, files[0])),
                 os.path.join(out, "backgrounds", name), quality=90)
        bgs.append({"file": name, "source": "plasma-workspace-wallpapers %s" % PLASMA_VERSION,
                    "license": "GPL-2+"})
    with open(os.path.join(out, "backgrounds", "backgrounds.json"), "w", encoding="utf-8") as f:
        json.dump({"backgrounds": bgs}, f, indent=1)
        f.write("\n")
    counts["backgrounds"] = len(bgs)
    log("backgrounds: %d" % len(bgs))

    # --- MANIFEST.json, LICENSES.md
    packages = [
        {"name": "sweethome3d-furniture", "version": SH3D_VERSION, "source": "debian",
         "license": "CC0-1.0 (BlendSwap-CC-0), CC-BY-3.0 (BlendSwap-CC-BY, Scopia), "
                    "CC-BY-3.0-US (KatorLegaz)",
         "used_for": "object sprites (catalogue icons), table textures"},
        {"name": "@lobehub/fluent-emoji-3d", "version": FLUENT_VERSION, "source": "npm",
         "license": "MIT", "used_for": "object sprites (Fluent 3D emoji)"},
        {"name": "emoji-datasource", "version": EMOJI_DS_VERSION, "source": "npm",
         "license": "MIT", "used_for": "emoji names and categories (emoji.json)"},
        {"name": "gimp-data", "version": GIMP_VERSION, "source": "debian", "license": "GPL-3+",
         "used_for": "table textures (GIMP .pat patterns)"},
        {"name": "mate-backgrounds", "version": MATE_VERSION, "source": "debian",
         "license": "GPL-2+", "used_for": "table texture (nature/Wood.jpg), background photos"},
        {"name": "plasma-workspace-wallpapers", "version": PLASMA_VERSION, "source": "debian",
         "license": "GPL-2+", "used_for": "background photos"},
    ]
    with open(os.path.join(out, "MANIFEST.json"), "w", encoding="utf-8") as f:
        json.dump({"data_version": a.data_version, "packages": packages, "counts": counts}, f,
                  indent=1)
        f.write("\n")
    lines = ["# Licences of the fetched data", "",
             "Generated by tools/fetch_data.sh (data version %d). Licences are taken from each "
             "Debian package's copyright file and the npm packages' package.json." % a.data_version,
             ""]
    for p in packages:
        lines.append("- **%s %s** (%s): %s. Used for: %s." % (
            p["name"], p["version"], p["source"], p["license"], p["used_for"]))
    lines += ["", "Fluent Emoji artwork: Microsoft, MIT licence (as packaged by "
              "@lobehub/fluent-emoji-3d).", "",
              "## Attribution (CC-BY items)", "",
              "Sweet Home 3D catalogue models as converted by eTeks (Sweet Home 3D); "
              "title, creator, licence:", ""]
    for i in sorted(kept, key=lambda i: i["id"]):
        if i["license"].startswith("CC-BY"):
            lines.append("- objects/%s: \"%s\" by %s, %s (%s)" % (
                i["file"], i["title"], i["creator"], i["license"], i["source"]))
    for t in textures:
        if t["license"].startswith("CC-BY"):
            lines.append("- textures/%s: texture of \"%s\" from the %s library, %s (%s)" % (
                t["file"], t["title"], t["creator"], t["license"], t["source"]))
    with open(os.path.join(out, "LICENSES.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
