<?xml version="1.0" encoding="UTF-8"?>
<?xml-model href="https://pds.nasa.gov/pds4/pds/v1/PDS4_PDS_1B00.sch" schematypens="http://purl.oclc.org/dsdl/schematron"?>
<Product_Observational xmlns="http://pds.nasa.gov/pds4/pds/v1" xmlns:rv_nav="http://rover-vision.invalid/pds4/synth_ch3_nav/v1" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="http://pds.nasa.gov/pds4/pds/v1 https://pds.nasa.gov/pds4/pds/v1/PDS4_PDS_1B00.xsd">
    <Identification_Area>
        <logical_identifier>urn:isro:isda:ch3_chr.nav:data_calibrated:ch3_nav_ncl_20230825t1040153807_d_img_d32_003</logical_identifier>
        <version_id>1.0</version_id>
        <title>Chandrayaan-3 Rover NavCam calibrated left camera image 2023-08-25T10:40:15.3807Z</title>
        <information_model_version>1.11.0.0</information_model_version>
        <product_class>Product_Observational</product_class>
        <Citation_Information>
            <author_list>rover-vision</author_list>
            <publication_year>2023</publication_year>
            <description>NavCam calibrated left camera image. Synthetic data written by rover-vision; not an ISRO product.</description>
        </Citation_Information>
    </Identification_Area>
    <Observation_Area>
        <Time_Coordinates>
            <start_date_time>2023-08-25T10:40:15.3807Z</start_date_time>
            <stop_date_time>2023-08-25T10:40:15.3877Z</stop_date_time>
        </Time_Coordinates>
        <Primary_Result_Summary>
            <purpose>Science</purpose>
            <processing_level>Calibrated</processing_level>
        </Primary_Result_Summary>
        <Investigation_Area>
            <name>Chandrayaan-3</name>
            <type>Mission</type>
            <Internal_Reference>
                <lid_reference>urn:isro:isda:ch3_chr:context:mission</lid_reference>
                <reference_type>data_to_investigation</reference_type>
            </Internal_Reference>
        </Investigation_Area>
        <Observing_System>
            <name>Chandrayaan-3</name>
            <Observing_System_Component>
                <name>Chandrayaan-3 Rover Module</name>
                <type>Spacecraft</type>
                <Internal_Reference>
                    <lid_reference>urn:isro:isda:ch3_chr:context:inst_host_spacecraft</lid_reference>
                    <reference_type>is_instrument_host</reference_type>
                </Internal_Reference>
            </Observing_System_Component>
            <Observing_System_Component>
                <name>Navigational Camera</name>
                <type>Instrument</type>
                <Internal_Reference>
                    <lid_reference>urn:isro:isda:ch3_chr:context:inst_nav</lid_reference>
                    <reference_type>is_instrument</reference_type>
                </Internal_Reference>
            </Observing_System_Component>
        </Observing_System>
        <Target_Identification>
            <name>Moon</name>
            <type>Satellite</type>
            <Internal_Reference>
                <lid_reference>urn:nasa:pds:context:target:satellite.earth.moon</lid_reference>
                <reference_type>data_to_target</reference_type>
            </Internal_Reference>
        </Target_Identification>
        <Mission_Area>
            <rv_nav:NavCam_Parameters>
                <rv_nav:gain_setting>2</rv_nav:gain_setting>
                <rv_nav:integration_time_lines>20</rv_nav:integration_time_lines>
                <rv_nav:integration_time unit="ms">7.0</rv_nav:integration_time>
                <rv_nav:selected_frame_index>3</rv_nav:selected_frame_index>
                <rv_nav:Inclinometer>
                    <rv_nav:inclinometer_date_time>2023-08-25T10:40:12.8807Z</rv_nav:inclinometer_date_time>
                    <rv_nav:roll unit="deg">-1.375</rv_nav:roll>
                    <rv_nav:pitch unit="deg">0.625</rv_nav:pitch>
                </rv_nav:Inclinometer>
            </rv_nav:NavCam_Parameters>
        </Mission_Area>
    </Observation_Area>
    <File_Area_Observational>
        <File>
            <file_name>ch3_nav_ncl_20230825T1040153807_d_img_d32_003.png</file_name>
            <file_size unit="byte">206</file_size>
            <md5_checksum>fe43c45bccd41f8ce91ed33063b3d763</md5_checksum>
        </File>
        <Array_2D_Image>
            <offset unit="byte">0</offset>
            <axes>2</axes>
            <axis_index_order>Last Index Fastest</axis_index_order>
            <description>8-bit grey image, PNG encoded</description>
            <Element_Array>
                <data_type>UnsignedByte</data_type>
            </Element_Array>
            <Axis_Array>
                <axis_name>Line</axis_name>
                <elements>48</elements>
                <sequence_number>1</sequence_number>
            </Axis_Array>
            <Axis_Array>
                <axis_name>Sample</axis_name>
                <elements>64</elements>
                <sequence_number>2</sequence_number>
            </Axis_Array>
        </Array_2D_Image>
    </File_Area_Observational>
</Product_Observational>
